"""The building blocks of the policy and critic trunks: :class:`NetConfig`, the encoder and the
global decoder (the architecture is described in :mod:`deepexplore.policy.network`).

They live apart from the networks so that both the networks and the packed inference copy of
their weights (:mod:`deepexplore.policy.inference`, which reads these modules' layers) can
import them: the networks build these modules and choose the path of each forward pass, the
inference copy only packs and runs them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from deepexplore.policy.attention import NeighbourAttention, NeighbourIndex, NeighbourList
from deepexplore.policy.precision import MixedLinear, Precision


@dataclass(frozen=True)
class NetConfig:
    """Sizes of the networks; defaults are the paper's (ARiADNE's) values."""

    # Node features read: 4 = the paper's (x, y, utility, guidepost); 5 adds the graph path
    # length from the robot, 6 the frontier cost-to-go (deepexplore.graph.informative.NODE_FEATURES).
    input_dim: int = 4
    embed_dim: int = 128
    n_heads: int = 8
    n_layers: int = 6
    ff_dim: int = 512
    tanh_clip: float = 10.0
    precision: Precision = "fp32"

    def with_(self, **changes) -> "NetConfig":
        return replace(self, **changes)

    def to_dict(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------------------------
# Encoder / decoder
# --------------------------------------------------------------------------------------------


class FeedForward(nn.Module):
    """d -> ff -> d with ReLU (the hidden activation stays bf16 in bf16 mode)."""

    def __init__(self, embed_dim: int, ff_dim: int):
        super().__init__()
        self.fc1 = MixedLinear(embed_dim, ff_dim, keep_low=True)
        self.fc2 = MixedLinear(ff_dim, embed_dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.relu(self.fc1(x)))


class EncoderLayer(nn.Module):
    """Pre-LayerNorm transformer layer with neighbour-only attention."""

    def __init__(self, embed_dim: int, n_heads: int, ff_dim: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(embed_dim)
        self.attn = NeighbourAttention(embed_dim, n_heads)
        self.norm2 = nn.LayerNorm(embed_dim)
        self.ff = FeedForward(embed_dim, ff_dim)

    def forward(self, x: Tensor, index: NeighbourIndex | NeighbourList) -> Tensor:
        x = x + self.attn(self.norm1(x), index)
        return x + self.ff(self.norm2(x))


class Encoder(nn.Module):
    """Node embedding + stacked neighbour-attention layers: (B, N, input_dim) -> (B, N, d)."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.embed = nn.Linear(cfg.input_dim, cfg.embed_dim)
        self.layers = nn.ModuleList(
            EncoderLayer(cfg.embed_dim, cfg.n_heads, cfg.ff_dim) for _ in range(cfg.n_layers)
        )

    def forward(self, features: Tensor, index: NeighbourIndex | NeighbourList) -> Tensor:
        h = self.embed(features)
        for layer in self.layers:
            h = layer(h, index)
        return h


class GlobalDecoder(nn.Module):
    """The current node attends to all real nodes; output h*c = W [attn_out, h_c] (B, d).

    Pre-LayerNorm like the encoder (query and memory share the first norm, as in the
    authors' code), followed by a feed-forward block, then the concatenation with the raw
    current-node feature and the projection back to d.
    """

    def __init__(self, cfg: NetConfig):
        super().__init__()
        d = cfg.embed_dim
        self.n_heads = cfg.n_heads
        self.norm1 = nn.LayerNorm(d)
        self.q = nn.Linear(d, d, bias=False)
        self.k = MixedLinear(d, d, bias=False)
        self.v = MixedLinear(d, d, bias=False)
        self.out = nn.Linear(d, d, bias=False)
        self.norm2 = nn.LayerNorm(d)
        self.ff = FeedForward(d, cfg.ff_dim)
        self.project = nn.Linear(2 * d, d)

    def forward(self, nodes: Tensor, current_h: Tensor, node_mask: Tensor) -> Tensor:
        b, n, d = nodes.shape
        heads = self.n_heads
        dh = d // heads
        mem = self.norm1(nodes)
        tgt = self.norm1(current_h)  # (B, d)
        q = self.q(tgt).view(b, heads, 1, dh)
        if self.k.compute_dtype is not None:
            mem = mem.to(self.k.compute_dtype)  # cast once for both projections
        k = self.k(mem).view(b, n, heads, dh).transpose(1, 2)  # (B, H, N, dh), a view
        v = self.v(mem).view(b, n, heads, dh).transpose(1, 2)
        attn = F.scaled_dot_product_attention(q, k, v, attn_mask=node_mask.view(b, 1, 1, n))
        h = current_h + self.out(attn.reshape(b, d))
        h = h + self.ff(self.norm2(h))
        return self.project(torch.cat([h, current_h], dim=-1))
