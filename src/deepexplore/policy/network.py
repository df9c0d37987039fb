"""Attention-based policy and critic networks of the paper (§IV-B, after ARiADNE).

Architecture (d = 128, 8 heads, 6 encoder layers, feed-forward 512, as in the paper and the
authors' code):

- **Node embedding**: ``Linear(4, d)`` of the normalised node features.
- **Encoder**: 6 pre-LayerNorm transformer layers (attention + residual, LayerNorm +
  feed-forward + residual). Each node attends *only to its graph neighbours* (the paper's
  edge mask ``M``), so stacking layers propagates information along the graph. The attention
  is computed sparsely (:class:`~deepexplore.policy.attention.NeighbourAttention`): cost and
  memory are ~N*K, not N^2, so large graphs stay cheap.
- **Decoder**: the current node's feature attends to all real nodes (a global summary), the
  result is concatenated with the current node's feature and projected back to d (h*c).
- **Policy head** (:class:`PolicyNet`): a single-head pointer layer, query h*c, keys the
  current node's neighbour features, compatibility ``q.k / sqrt(d)`` clipped by
  ``10 tanh(.)``; the logits of invalid slots are -inf, the policy is their softmax.
- **Critic head** (:class:`QNet`): same trunk with its own weights; one Q value per action
  slot from an MLP over ``[h*c, h_j]`` where ``h_j`` is the encoder feature of the node that
  slot j leads to (``action_nodes``). Why an MLP rather than the authors' single linear layer
  on the same concatenation: a linear head makes Q additive, ``Q = f(h*c) + g(h_j)``, so the
  only state/action interaction would be what the encoder already put into h_j; the MLP lets
  the head combine the global state with the action node, at a cost (B*K rows of 2d x d)
  that is negligible next to the encoder.

This module owns the networks' architecture and the choice of path for each forward pass;
the parts with their own reasons to be built the way they are live apart, each with its why:

- :mod:`deepexplore.policy.attention`: the sparse neighbour-only attention (CSR pattern,
  SDDMM/SpMM kernels, hand-written backward).
- :mod:`deepexplore.policy.layers`: :class:`NetConfig`, the encoder and the global decoder
  (imported here, and by the inference copy, which packs their weights).
- :mod:`deepexplore.policy.inference`: the packed copy of the weights that forward passes
  without autograd run (``fast_inference = False`` forces the modules' path).
- :mod:`deepexplore.policy.precision`: fp32 / bf16 / int8, and what ``precision="auto"``
  means. ``NetConfig.precision`` is the training job's: ``"fp32"`` (default), ``"bf16"``
  (the big Linear layers in bfloat16, fp32 master weights), or ``"auto"``.

Building a network changes nothing outside it: the glibc allocator setting that the networks
profit from is an explicit call of the entry points, :func:`deepexplore.runtime.configure_allocator`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor, nn

from deepexplore.graph.observation import to_tensors
from deepexplore.policy import native
from deepexplore.policy.attention import NeighbourIndex, NeighbourList, pad_tiny_graphs
from deepexplore.policy.inference import InferenceTrunk
from deepexplore.policy.layers import Encoder, GlobalDecoder, NetConfig
from deepexplore.policy.precision import Precision, set_precision


def widen_input(state: Mapping[str, Tensor], input_dim: int) -> dict[str, Tensor]:
    """A trunk's state dict with its node embedding widened to ``input_dim`` input features.

    The new features get zero weights, so the network computes exactly what it did before
    until training gives them weight: a trained model can be fine-tuned with extra features.
    """
    out = dict(state)
    w = state["encoder.embed.weight"]
    if input_dim < w.shape[1]:
        raise ValueError(f"cannot narrow the node embedding from {w.shape[1]} to {input_dim} features")
    out["encoder.embed.weight"] = torch.cat([w, w.new_zeros(w.shape[0], input_dim - w.shape[1])], dim=1)
    return out


def _gather_rows(nodes: Tensor, idx: Tensor) -> Tensor:
    """nodes (B, N, d), idx (B, ...) -> (B, ..., d)."""
    b, _, d = nodes.shape
    flat = idx.reshape(b, -1)
    out = torch.gather(nodes, 1, flat.unsqueeze(-1).expand(b, flat.shape[1], d))
    return out.view(*idx.shape, d)


class _GraphTrunk(nn.Module):
    """Encoder + decoder shared (architecturally, not in weights) by actor and critics."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.decoder = GlobalDecoder(cfg)
        self.precision = set_precision(self, cfg.precision)
        #: Forward passes without autograd (planner, rollouts, SAC targets) run
        #: :class:`InferenceTrunk`; False forces the modules' path (tests, benchmarks).
        self.fast_inference = True
        #: The packed path runs the encoder's q/k/v projections and feed-forward blocks in int8
        #: (``policy.int8``): the planner's default where the CPU has VNNI, never training's.
        self.inference_int8 = False
        #: The packed path runs the compiled CPU kernels (``policy.native``) where they are available;
        #: False keeps torch's sparse kernels (the benchmarks' baseline, the tests' reference).
        self.compiled_kernels = True
        #: Padded batches are encoded as one graph of their real nodes (:func:`pack_real_nodes`);
        #: False encodes every padded row (the baseline of ``benchmarks/bench_sac_update.py``).
        self.pack_batches = True
        self._inference: tuple[tuple[Tensor, ...], list[int], tuple[bool, bool], InferenceTrunk] | None = None

    def __getstate__(self) -> dict:
        # The packed copy is derived data: neither pickle nor deep-copy it.
        state = self.__dict__.copy()
        state["_inference"] = None
        return state

    def _apply(self, fn, recurse: bool = True):
        # .to(), .double(), share_memory() ... may swap parameter storage: repack.
        self.drop_inference_cache()
        return super()._apply(fn, recurse)

    def _load_from_state_dict(self, *args, **kwargs) -> None:
        # load_state_dict(assign=True) replaces the Parameter objects themselves: repack.
        self.drop_inference_cache()
        super()._load_from_state_dict(*args, **kwargs)

    def drop_inference_cache(self) -> None:
        """Forget the packed weights; the next forward pass without autograd repacks them."""
        self._inference = None

    def inference_trunk(self) -> InferenceTrunk | None:
        """The packed weights when this forward pass may use them, else None.

        Only without autograd (``no_grad`` / ``inference_mode``) and in fp32: training keeps
        the modules' differentiable path, bf16 its mixed-precision layers. The packed copy is
        rebuilt when a parameter changed in place (optimiser steps, ``load_state_dict``,
        ``copy_`` all bump ``Tensor._version``); checking the versions costs ~7 us, against
        ~270 us for walking ``self.parameters()``, so the parameter tuple is kept. Writes
        through ``param.data`` bypass the version counter: call :meth:`drop_inference_cache`
        after them.
        """
        if not self.fast_inference or torch.is_grad_enabled() or self.precision != "fp32":
            return None
        cached = self._inference
        flags = (bool(self.inference_int8), bool(self.compiled_kernels))
        if cached is None or cached[2] != flags or [p._version for p in cached[0]] != cached[1]:
            params = tuple(self.parameters())
            # Normal (not inference-mode) tensors, so that the cache also serves no_grad calls.
            with torch.inference_mode(False), torch.no_grad():
                packed = InferenceTrunk(self.encoder, self.decoder, pointer=self._pointer_layers(), int8=flags[0],
                                        compiled=flags[1])
                cached = self._inference = (params, [p._version for p in params], flags, packed)
        return cached[3]

    def _pointer_layers(self) -> tuple[nn.Linear, nn.Linear] | None:
        """The pointer head's (W_q, W_k) for the packed copy to fold; a critic has none."""
        return None

    def set_precision(self, precision: Precision) -> None:
        """Switch the big Linear layers between fp32 and bf16 (weights stay fp32)."""
        self.precision = set_precision(self, precision)

    def index(self, obs: Mapping[str, Tensor]) -> NeighbourIndex:
        return NeighbourIndex.from_obs(obs, self.cfg.n_heads)

    def input_features(self, features: Tensor) -> Tensor:
        """The first ``input_dim`` node features, which are the ones this network was trained on.

        Observations may carry more columns than an older model reads (see
        ``deepexplore.graph.informative.NODE_FEATURES``); fewer is an error.
        """
        have, need = features.shape[-1], self.cfg.input_dim
        if have < need:
            raise ValueError(f"the network reads {need} node features but the observation has {have}; "
                             "build observations with this version of deepexplore (Explorer.observation)")
        return features if have == need else features[..., :need]

    def trunk(
        self, obs: Mapping[str, Tensor], index: NeighbourIndex | None, fast: InferenceTrunk | None = None
    ) -> tuple[Tensor, Tensor]:
        """(node features (B, N, d), h*c (B, d)); with ``fast`` through the packed weights.

        A padded batch without ``index`` is encoded as one graph of its real nodes only
        (:func:`pack_real_nodes`): training batches of 50-270-node graphs are ~25-50 % padding,
        which the encoder's products would otherwise compute (and backpropagate) in full;
        padded rows of the result are zeros. ``fast`` runs the compiled CPU kernels where it
        can (``InferenceTrunk.neighbours``), which need neither ``index`` nor the tiny-graph
        padding; otherwise torch's sparse kernels run on ``index`` (built here when None)."""
        current = obs["current"].reshape(-1).to(torch.int64)
        node_mask = obs["node_mask"].to(torch.bool)
        packed = pack_real_nodes(obs) if index is None and self.pack_batches else None
        if packed is None:
            nodes, obs = self._encode(obs, index, fast)
            node_mask = obs["node_mask"].to(torch.bool)  # with the tiny-graph padding, if any
        else:
            sub_obs, rows = packed
            encoded, _ = self._encode(sub_obs, None, fast)
            b, n = node_mask.shape
            flat = encoded.new_zeros(b * n, encoded.shape[-1])
            nodes = flat.index_copy(0, rows, encoded[0, : rows.numel()]).view(b, n, -1)
        if fast is not None:
            return nodes, fast.decode(nodes, current, node_mask)
        current_h = _gather_rows(nodes, current.view(-1, 1)).squeeze(1)
        return nodes, self.decoder(nodes, current_h, node_mask)

    def _encode(self, obs: Mapping[str, Tensor], index: NeighbourIndex | None,
                fast: InferenceTrunk | None) -> tuple[Tensor, Mapping[str, Tensor]]:
        """(encoded nodes, the observation they belong to: ``obs`` or its tiny-graph padding)."""
        graph = fast.neighbours(obs) if fast is not None else None
        if fast is None and index is None and self._compiled_training(obs):
            index = NeighbourList.from_obs(obs)  # the compiled kernels' attention, forward and backward
        if graph is None and index is None:
            obs = pad_tiny_graphs(obs, self.cfg.n_heads)
            index = self.index(obs)
        features = self.input_features(obs["node_features"])
        if fast is not None:
            return fast.encode(features, graph if graph is not None else index), obs
        return self.encoder(features, index), obs

    def _compiled_training(self, obs: Mapping[str, Tensor]) -> bool:
        """Whether the modules' path (training's) may run the compiled attention kernels: fp32 on
        the CPU, a head layout they take, ``compiled_kernels`` on."""
        feats = obs["node_features"]
        cfg = self.cfg
        return (self.compiled_kernels and self.precision == "fp32" and feats.device.type == "cpu"
                and feats.dtype == torch.float32 and obs["neighbors"].shape[-1] <= native.MAX_NEIGHBOURS
                and native.supports(cfg.n_heads, cfg.embed_dim // cfg.n_heads))


def pack_real_nodes(obs: Mapping[str, Tensor]) -> tuple[dict[str, Tensor], Tensor] | None:
    """A padded batch's real nodes as one graph: (observation (1, R, ...) with ``node_features``,
    ``neighbors`` renumbered into it, ``neighbor_mask``, ``node_mask``; the R flat row indices
    b * N + j they came from), or None where nothing is padded (one graph, or all full).

    The encoder is row-wise apart from its neighbour attention, which never crosses graphs,
    so the real nodes' encodings are those of the padded batch. Padded nodes are masked out of
    every real node's neighbours; masked slots may point anywhere (they are renumbered to row 0
    of the packed graph, or kept in range) and stay masked."""
    node_mask = obs["node_mask"].to(torch.bool)
    b, n = node_mask.shape
    flat_mask = node_mask.reshape(-1)
    rows = flat_mask.nonzero().squeeze(1)
    r = rows.numel()
    if b == 1 or r == b * n or r == 0:
        return None
    # Packed position of every flat row (padded rows map to their predecessor: only masked slots
    # can point at them).
    position = (torch.cumsum(flat_mask.to(torch.int64), 0) - 1).clamp_min(0)
    neighbors = obs["neighbors"].to(torch.int64)
    k = neighbors.shape[-1]
    offset = (torch.arange(b, device=neighbors.device) * n).view(b, 1, 1)
    flat_neighbours = (neighbors.clamp(0, n - 1) + offset).reshape(b * n, k)
    packed = {
        "node_features": obs["node_features"].reshape(b * n, -1)[rows].unsqueeze(0),
        "neighbors": position[flat_neighbours[rows]].unsqueeze(0),
        "neighbor_mask": obs["neighbor_mask"].to(torch.bool).reshape(b * n, k)[rows].unsqueeze(0),
        "node_mask": torch.ones(1, r, dtype=torch.bool, device=node_mask.device),
    }
    return packed, rows


class PolicyNet(_GraphTrunk):
    """π(a | o): logits (B, K) over the current node's neighbour slots, -inf where invalid."""

    def __init__(self, cfg: NetConfig | None = None, **overrides):
        super().__init__((cfg or NetConfig()).with_(**overrides))
        d = self.cfg.embed_dim
        self.pointer_q = nn.Linear(d, d, bias=False)
        self.pointer_k = nn.Linear(d, d, bias=False)

    def _pointer_layers(self) -> tuple[nn.Linear, nn.Linear]:
        return self.pointer_q, self.pointer_k

    def forward(self, obs: Mapping[str, Tensor], index: NeighbourIndex | None = None) -> Tensor:
        fast = self.inference_trunk()
        nodes, h_star = self.trunk(obs, index, fast)
        cur = obs["current"].reshape(-1).to(torch.int64)
        ar = torch.arange(cur.numel(), device=cur.device)
        nbr = obs["neighbors"][ar, cur].to(torch.int64)  # (B, K)
        valid = obs["neighbor_mask"][ar, cur].to(torch.bool)
        if fast is not None:
            u = fast.pointer_scores(h_star, _gather_rows(nodes, nbr))
        else:
            keys = self.pointer_k(_gather_rows(nodes, nbr))  # (B, K, d)
            query = self.pointer_q(h_star)  # (B, d)
            u = torch.matmul(keys, query.unsqueeze(-1)).squeeze(-1) / math.sqrt(keys.shape[-1])
        logits = self.cfg.tanh_clip * torch.tanh(u)
        return logits.masked_fill(~valid, float("-inf"))

    @torch.inference_mode()
    def act(self, obs: Mapping[str, np.ndarray], greedy: bool = True, generator=None) -> int:
        """Action slot for one numpy observation: argmax if ``greedy`` else a sample.

        ``generator``: a ``torch.Generator`` or a ``numpy.random.Generator`` (or None for
        torch's global RNG). Runs without autograd on the trimmed graph (no padding).
        """
        logits = self.forward(to_tensors(obs))[0]
        if greedy:
            return int(torch.argmax(logits))
        probs = torch.softmax(logits.float(), dim=-1)
        if isinstance(generator, np.random.Generator):
            p = probs.double().numpy()
            return int(generator.choice(p.shape[0], p=p / p.sum()))
        return int(torch.multinomial(probs, 1, generator=generator))


class QNet(_GraphTrunk):
    """Q(s, a) for each action slot: (B, K), 0 at invalid slots (ignore them via the mask).

    Reads ``action_nodes`` (B, K) / ``action_mask`` (B, K) of a critic observation: slot j
    leads to node ``action_nodes[j]`` of the critic's graph. Head: MLP([h*c, h_j]) -> 1.
    """

    def __init__(self, cfg: NetConfig | None = None, **overrides):
        super().__init__((cfg or NetConfig()).with_(**overrides))
        d = self.cfg.embed_dim
        self.q_head = nn.Sequential(nn.Linear(2 * d, d), nn.ReLU(), nn.Linear(d, 1))

    def forward(self, obs: Mapping[str, Tensor], index: NeighbourIndex | None = None) -> Tensor:
        nodes, h_star = self.trunk(obs, index, self.inference_trunk())
        action_nodes = obs["action_nodes"].to(torch.int64)
        valid = obs["action_mask"].to(torch.bool)
        h_a = _gather_rows(nodes, action_nodes)  # (B, K, d)
        x = torch.cat([h_star.unsqueeze(1).expand_as(h_a), h_a], dim=-1)
        q = self.q_head(x).squeeze(-1)
        return q.masked_fill(~valid, 0.0)
