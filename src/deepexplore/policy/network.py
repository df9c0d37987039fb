"""Attention-based policy and critic networks of the paper (§IV-B, after ARiADNE).

Architecture (d = 128, 8 heads, 6 encoder layers, feed-forward 512, as in the paper and the
authors' code):

- **Node embedding**: ``Linear(4, d)`` of the normalised node features.
- **Encoder**: 6 pre-LayerNorm transformer layers (attention + residual, LayerNorm +
  feed-forward + residual). Each node attends *only to its graph neighbours* (the paper's
  edge mask ``M``), so stacking layers propagates information along the graph. The attention
  is computed sparsely (:class:`NeighbourAttention`): cost and memory are ~N*K, not N^2, so
  large graphs stay cheap.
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

Sparse neighbour attention. Per head h, the attention over neighbours is a sparse matrix
``W_h`` (row i has the K entries ``w_ij`` at columns ``neighbors[i, j]``). Interleaving the
heads node-major gives one CSR matrix with B*N*H rows and exactly K entries per row, whose
rows are those of the (B*N, d) q/k/v projections viewed as (B*N*H, d/H), so

- scores are an SDDMM (``torch.sparse.sampled_addmm``: q_i.k_j only at the graph's edges,
  with the padded slots' -inf bias as its input),
- the output is an SpMM (CSR @ dense, MKL),
- the backward pass is written by hand with the same two kernels and the transposed
  pattern, computed once per batch and shared by the 6 layers.

Nothing of size B*N*K*d is ever materialised: gathering K neighbour keys and values for each
node (B*N*K*d floats, 170 MB per tensor at B=64, N=260) is memory-bound on a CPU: the
gathered weighted sum alone took ~180 ms against 9 ms for the SpMM (B=64, N=260), and a
gather-based layer for one N=260 graph took ~1.2 ms against 0.35 ms.
Padded neighbour slots point at the node itself with weight exactly 0; a row without any
real neighbour (a padded node) attends to itself so that its softmax stays finite.

Inference. Forward passes without autograd (the planner, rollout workers, SAC's target
values) go through :class:`_InferenceTrunk`: the same math on a cached, re-packed copy of the
weights (transposed for MKL, decoder and pointer key projections folded into their query,
residuals accumulated in place, attention buffers reused across layers), ~1.35-1.4x faster
for one 200-260-node graph on one core (``benchmarks/bench_drl.py`` prints both paths).
Training keeps the modules' differentiable path; ``fast_inference = False`` forces it.

Precision. ``precision="bf16"`` runs the big Linear layers (attention in/out projections and
feed-forward) in bfloat16 with fp32 master weights, fp32 residual stream, LayerNorm, softmax
and sparse attention. It only pays on CPUs with AMX/AVX512-BF16 (or on GPUs); on CPUs without
them bf16 matmuls are emulated and ~3x *slower* than fp32, so ``"fp32"`` is the default and
``"auto"`` picks bf16 only where the CPU has AMX tiles.
"""

from __future__ import annotations

import ctypes
import math
import os
import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from typing import Literal, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from deepexplore.policy.batch import to_tensors
from deepexplore.policy import int8 as int8_ops

Precision = Literal["fp32", "bf16", "auto"]

# torch warns once per process that sparse CSR support is "beta"; the ops used here
# (CSR @ dense, sampled_addmm) are tested against a dense reference in the test suite.
warnings.filterwarnings("ignore", message=".*Sparse CSR tensor support is in beta.*")
warnings.filterwarnings("ignore", message=".*Sparse invariant checks are implicitly disabled.*")


@dataclass(frozen=True)
class NetConfig:
    """Sizes of the networks; defaults are the paper's (ARiADNE's) values."""

    # Node features read: 4 = the paper's (x, y, utility, guidepost); 5 adds the graph path
    # length from the robot (deepexplore.graph.informative.NODE_FEATURES).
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


def resolve_precision(precision: Precision) -> Literal["fp32", "bf16"]:
    """``"auto"`` means bf16 where the CPU has AMX tiles (bf16 matmuls ~8x fp32), else fp32."""
    if precision == "auto":
        try:
            amx = bool(torch.cpu._is_amx_tile_supported())  # type: ignore[attr-defined]
        except Exception:  # pragma: no cover - very old / exotic builds
            amx = False
        return "bf16" if amx else "fp32"
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"precision must be 'fp32', 'bf16' or 'auto', not {precision!r}")
    return precision


_ALLOCATOR_DONE = False


def configure_allocator() -> bool:
    """Make glibc malloc keep freed memory instead of returning it to the OS (idempotent).

    By default glibc serves allocations above its mmap threshold (128 kB, growing to at most
    32 MB) with fresh ``mmap`` pages and unmaps them on free, so activations are page-faulted
    in again on every forward: B*N*512 floats = 34 MB in a learner update, 0.5 MB for one
    graph. ``M_MMAP_MAX = 0`` serves them from the heap and a 1 GB ``M_TRIM_THRESHOLD``
    keeps the heap, so memory is reused warm. Measured here: ReLU / copy of a 34 MB tensor
    2.5x faster, minor page faults per learner update from ~200k-375k to ~0, a whole update
    ~5-10 % faster (a noisy, shared machine). Cost: the process's RSS stays at its peak.
    Called when a :class:`PolicyNet` or :class:`QNet` is built (planner, rollout workers and
    learner all profit); set ``DEEPEXPLORE_NO_MALLOPT=1`` to skip it. Returns False where
    glibc's ``mallopt`` is unavailable (nothing changes then).
    """
    global _ALLOCATOR_DONE
    if _ALLOCATOR_DONE:
        return True
    if os.environ.get("DEEPEXPLORE_NO_MALLOPT"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_max = -1, -4
        ok = bool(libc.mallopt(m_mmap_max, 0)) and bool(libc.mallopt(m_trim_threshold, 1 << 30))
    except (OSError, AttributeError):
        return False
    _ALLOCATOR_DONE = ok
    return ok


# --------------------------------------------------------------------------------------------
# Mixed-precision Linear
# --------------------------------------------------------------------------------------------


class MixedLinear(nn.Linear):
    """``nn.Linear`` that can compute in bfloat16 while keeping fp32 weights.

    ``compute_dtype`` None means plain fp32. With bf16, input, weight and bias are cast to
    bf16 for the matmul (fp32 accumulation inside oneDNN/MKL); the result is returned in fp32
    unless ``keep_low`` (used for the feed-forward's hidden layer, whose ReLU and second
    matmul then stay in bf16 and halve the memory traffic of the widest activation).
    """

    def __init__(self, in_features: int, out_features: int, bias: bool = True, keep_low: bool = False):
        super().__init__(in_features, out_features, bias=bias)
        self.compute_dtype: torch.dtype | None = None
        self.keep_low = keep_low

    def forward(self, x: Tensor) -> Tensor:
        cd = self.compute_dtype
        if cd is None:
            if x.dtype != self.weight.dtype:
                x = x.to(self.weight.dtype)
            return F.linear(x, self.weight, self.bias)
        bias = None if self.bias is None else self.bias.to(cd)
        y = F.linear(x.to(cd), self.weight.to(cd), bias)
        return y if self.keep_low else y.float()


def set_precision(module: nn.Module, precision: Precision) -> Literal["fp32", "bf16"]:
    """Switch every :class:`MixedLinear` inside ``module``; returns the resolved precision."""
    resolved = resolve_precision(precision)
    dtype = torch.bfloat16 if resolved == "bf16" else None
    for m in module.modules():
        if isinstance(m, MixedLinear):
            m.compute_dtype = dtype
    return resolved


# --------------------------------------------------------------------------------------------
# Sparse neighbour attention
# --------------------------------------------------------------------------------------------


class NeighbourIndex:
    """CSR pattern of a batch's neighbour graph, with the heads interleaved node-major.

    Row ``(b*N + i)*H + h`` (node i of graph b, head h) has exactly K entries, at columns
    ``(b*N + neighbors[b, i, j])*H + h``. Node-major rows mean that q, k, v and the output
    are plain (B*N, d) projections viewed as (B*N*H, d/H): no head permutes/copies.

    Padded neighbour slots point at the node itself and carry a -inf score bias; a row with
    no real neighbour at all (a padded node) attends to itself, so every softmax row is
    finite. Built once per batch and shared by all encoder layers (and by twin critics that
    see the same graphs); the transposed pattern, needed only for backward, is built lazily.
    """

    def __init__(self, neighbors: Tensor, neighbor_mask: Tensor, n_heads: int):
        if neighbors.dim() != 3:
            raise ValueError(f"neighbors must be (B, N, K), got {tuple(neighbors.shape)}")
        b, n, k = neighbors.shape
        self.batch, self.nodes, self.k, self.n_heads = b, n, k, n_heads
        self.device = dev = neighbors.device
        bn = b * n
        self.rows = bn * n_heads
        nnz = self.rows * k
        itype = torch.int32 if nnz < 2**31 - 1 else torch.int64
        self.itype = itype
        mask = neighbor_mask.to(torch.bool).reshape(bn, k)
        own = torch.arange(bn, dtype=torch.int64, device=dev).view(bn, 1)
        flat = neighbors.to(torch.int64).reshape(bn, k)
        if b > 1:
            flat = flat + (torch.arange(b, dtype=torch.int64, device=dev) * n).repeat_interleave(n).view(bn, 1)
        # Padded slots, and every slot of a row without real neighbours, point at the node itself.
        cols_node = torch.where(mask, flat, own)
        empty = ~mask.any(dim=1)
        if bool(empty.any()):
            mask = mask.clone()
            mask[empty, 0] = True
        self.cols_node = cols_node.reshape(-1)
        self.mask = mask.view(bn, 1, k)  # the softmax's support, broadcast over heads
        # In the index dtype from the start (the int64 broadcast add was the slowest step here).
        heads = torch.arange(n_heads, dtype=itype, device=dev).view(1, n_heads, 1)
        self.col = (cols_node.to(itype).view(bn, 1, k) * n_heads + heads).reshape(-1)
        self.crow = torch.arange(0, nnz + 1, k, dtype=itype, device=dev)
        self._bias: dict[torch.dtype, Tensor] = {}
        self._zeros: dict[torch.dtype, Tensor] = {}
        self._scratch: dict[tuple[torch.dtype, int], tuple[Tensor, Tensor]] = {}
        self._transpose: tuple[Tensor, Tensor, Tensor] | None = None

    @classmethod
    def from_obs(cls, obs: Mapping[str, Tensor], n_heads: int) -> "NeighbourIndex":
        return cls(obs["neighbors"], obs["neighbor_mask"], n_heads)

    def csr(self, values: Tensor) -> Tensor:
        """Sparse (rows x rows) CSR matrix with this pattern and ``values`` (nnz,)."""
        return torch.sparse_csr_tensor(
            self.crow, self.col, values, size=(self.rows, self.rows), check_invariants=False
        )

    def score_bias(self, dtype: torch.dtype) -> Tensor:
        """The pattern with values 0 (real neighbour) / -inf (padded slot)."""
        if dtype not in self._bias:
            bn, k = self.batch * self.nodes, self.k
            bias = torch.zeros(bn, 1, k, dtype=dtype, device=self.device).masked_fill_(~self.mask, float("-inf"))
            self._bias[dtype] = self.csr(bias.expand(bn, self.n_heads, k).reshape(-1))
        return self._bias[dtype]

    def scratch(self, dtype: torch.dtype, head_dim: int) -> tuple[Tensor, Tensor]:
        """(scores CSR, output (rows, head_dim)): buffers that passes without autograd reuse.

        Every encoder layer overwrites them, so they only serve callers that consume a layer's
        attention output before the next layer runs (:class:`_InferenceTrunk`).
        """
        key = (dtype, head_dim)
        if key not in self._scratch:
            scores = self.csr(torch.empty(self.col.numel(), dtype=dtype, device=self.device))
            out = torch.empty(self.rows, head_dim, dtype=dtype, device=self.device)
            self._scratch[key] = (scores, out)
        return self._scratch[key]

    def zeros(self, dtype: torch.dtype) -> Tensor:
        """The pattern with zero values (sampled_addmm's ``input`` with beta=0 must be finite)."""
        if dtype not in self._zeros:
            self._zeros[dtype] = self.csr(torch.zeros(self.col.numel(), dtype=dtype, device=self.device))
        return self._zeros[dtype]

    def transpose(self) -> tuple[Tensor, Tensor, Tensor]:
        """(crow_T, col_T, perm): CSR of the transposed pattern; ``values[perm]`` are its values.

        Derived from one argsort of the B*N*K node-level columns (not of the H times larger
        head-level pattern): row (j, h) of the transpose holds, in sorted order, the entries
        (i, h, slot) with neighbors[i, slot] = j.
        """
        if self._transpose is None:
            k, bn, heads, dev = self.k, self.batch * self.nodes, self.n_heads, self.device
            cols = self.cols_node
            perm_node = torch.argsort(cols, stable=True)
            counts = torch.bincount(cols, minlength=bn)
            starts = torch.cumsum(counts, 0) - counts
            target = cols[perm_node]  # sorted
            offset = torch.arange(cols.numel(), dtype=torch.int64, device=dev) - starts[target]
            src_node = torch.div(perm_node, k, rounding_mode="floor")
            slot = perm_node - src_node * k
            h = torch.arange(heads, dtype=torch.int64, device=dev).view(heads, 1)
            dest = (heads * starts[target] + offset).view(1, -1) + h * counts[target].view(1, -1)
            src_row = src_node.view(1, -1) * heads + h
            col = torch.empty(heads * cols.numel(), dtype=torch.int64)
            perm = torch.empty_like(col)
            col[dest.reshape(-1)] = src_row.reshape(-1)
            perm[dest.reshape(-1)] = (src_row * k + slot.view(1, -1)).reshape(-1)
            row_starts = heads * starts.view(bn, 1) + h.view(1, heads) * counts.view(bn, 1)
            crow = torch.cat([row_starts.reshape(-1), torch.tensor([heads * cols.numel()], device=dev)])
            self._transpose = (crow.to(self.itype), col.to(self.itype), perm)
        return self._transpose

    def csr_t(self, values: Tensor) -> Tensor:
        """Transposed CSR matrix for ``values`` given in the forward pattern's order."""
        crow, col, perm = self.transpose()
        return torch.sparse_csr_tensor(
            crow, col, values.index_select(0, perm), size=(self.rows, self.rows), check_invariants=False
        )


def _masked_softmax(scores: Tensor, mask: Tensor) -> Tensor:
    """Softmax over the last axis restricted to ``mask``; all-masked rows give zeros."""
    s = scores.masked_fill(~mask, float("-inf"))
    m = s.amax(dim=-1, keepdim=True)
    m = torch.where(torch.isfinite(m), m, torch.zeros_like(m))
    e = torch.exp(s - m)
    denom = e.sum(dim=-1, keepdim=True)
    return e / denom.clamp_min(torch.finfo(e.dtype).tiny)


def _sparse_attention(
    q: Tensor, k: Tensor, v: Tensor, index: NeighbourIndex, scale: float, reuse: bool = False
) -> tuple[Tensor, Tensor]:
    """(output (rows, dh), weights (rows, K)): the forward pass shared by autograd and inference.

    ``reuse`` (no autograd only) writes the scores and the output into the index's scratch
    buffers: ``sampled_addmm`` into its own input skips copying the whole pattern (values
    and indices) into a fresh result, and the SpMM skips an allocation; ~1.13x on this
    function for a 216-node graph. The output is then overwritten by the next call.
    """
    # SDDMM with the -inf bias of padded slots as its input: masked scores in one pass.
    bias = index.score_bias(q.dtype)
    if reuse:
        scores, out = index.scratch(q.dtype, q.shape[1])
        scores.values().copy_(bias.values())
        torch.sparse.sampled_addmm(scores, q, k.t(), beta=1.0, alpha=scale, out=scores)
    else:
        scores = torch.sparse.sampled_addmm(bias, q, k.t(), beta=1.0, alpha=scale)
    w = torch.softmax(scores.values().view(-1, index.k), dim=-1)
    weights = index.csr(w.view(-1))
    if reuse:
        return torch.mm(weights, v, out=out), w
    return weights @ v, w


class _NeighbourAttentionFn(torch.autograd.Function):
    """softmax_j(q_i . k_{n(i,j)} * scale) v_{n(i,j)}; q, k, v (B*N*H, dh) node-major."""

    @staticmethod
    def forward(ctx, q: Tensor, k: Tensor, v: Tensor, index: NeighbourIndex, scale: float) -> Tensor:
        out, w = _sparse_attention(q, k, v, index, scale)
        ctx.save_for_backward(q, k, v, w)
        ctx.index = index
        ctx.scale = scale
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        q, k, v, w = ctx.saved_tensors
        index: NeighbourIndex = ctx.index
        grad_out = grad_out.contiguous()
        need_q, need_k, need_v = ctx.needs_input_grad[:3]
        gv = index.csr_t(w.view(-1)) @ grad_out if need_v else None
        gq = gk = None
        if need_q or need_k:
            gw = torch.sparse.sampled_addmm(index.zeros(v.dtype), grad_out, v.t(), beta=0.0)
            gw = gw.values().view(-1, index.k)
            gs = w * (gw - (w * gw).sum(dim=-1, keepdim=True))
            gs = gs.mul_(ctx.scale).view(-1)
            if need_q:
                gq = index.csr(gs) @ k
            if need_k:
                gk = index.csr_t(gs) @ q
        return gq, gk, gv, None, None


def neighbour_attention(
    q: Tensor, k: Tensor, v: Tensor, index: NeighbourIndex, scale: float | None = None
) -> Tensor:
    """Sparse attention of every node over its graph neighbours.

    ``q``, ``k``, ``v``: (B*N*H, dh), node-major (row ``(b*N + i)*H + h``, i.e. a (B*N, d)
    projection viewed per head). Returns (B*N*H, dh). Differentiable in q, k and v
    (hand-written backward, see :class:`_NeighbourAttentionFn`). A row with no real neighbour
    attends to itself; duplicate real neighbours in a row count twice.
    """
    if scale is None:
        scale = 1.0 / math.sqrt(q.shape[-1])
    return _NeighbourAttentionFn.apply(q.contiguous(), k.contiguous(), v.contiguous(), index, float(scale))


def dense_masked_attention(q: Tensor, k: Tensor, v: Tensor, mask: Tensor, scale: float | None = None) -> Tensor:
    """Reference (tests only): dense attention with a boolean (…, N, N) mask, True = attend.

    ``q``, ``k``, ``v`` (…, N, dh). A row whose mask is all False attends to itself, matching
    :func:`neighbour_attention`. Costs N^2, which is what the sparse version avoids.
    """
    if scale is None:
        scale = 1.0 / math.sqrt(q.shape[-1])
    n = mask.shape[-1]
    eye = torch.eye(n, dtype=torch.bool, device=mask.device)
    mask = mask | (eye & ~mask.any(dim=-1, keepdim=True))
    scores = torch.matmul(q, k.transpose(-1, -2)) * scale
    w = _masked_softmax(scores, mask)
    return torch.matmul(w, v)


class NeighbourAttention(nn.Module):
    """Multi-head self-attention where each node attends only to its graph neighbours.

    Input (B, N, d), output (B, N, d). Q, K and V are three (B*N, d) projections whose rows,
    viewed as (B*N*H, d/H), are exactly the rows of the CSR pattern of
    :class:`NeighbourIndex` (no permute copies in forward or backward).
    """

    def __init__(self, embed_dim: int, n_heads: int):
        super().__init__()
        if embed_dim % n_heads:
            raise ValueError("embed_dim must be divisible by n_heads")
        self.embed_dim, self.n_heads = embed_dim, n_heads
        self.head_dim = embed_dim // n_heads
        self.q = MixedLinear(embed_dim, embed_dim, bias=False)
        self.k = MixedLinear(embed_dim, embed_dim, bias=False)
        self.v = MixedLinear(embed_dim, embed_dim, bias=False)
        self.out = MixedLinear(embed_dim, embed_dim, bias=False)

    def forward(self, x: Tensor, index: NeighbourIndex) -> Tensor:
        b, n, d = x.shape
        rows, dh = b * n * self.n_heads, self.head_dim
        if self.q.compute_dtype is not None:
            x = x.to(self.q.compute_dtype)  # cast once for the three projections
        q = self.q(x).view(rows, dh)
        k = self.k(x).view(rows, dh)
        v = self.v(x).view(rows, dh)
        o = neighbour_attention(q, k, v, index, 1.0 / math.sqrt(dh))
        return self.out(o.view(b, n, d))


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

    def forward(self, x: Tensor, index: NeighbourIndex) -> Tensor:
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

    def forward(self, features: Tensor, index: NeighbourIndex) -> Tensor:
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


def _pad_tiny_graphs(obs: Mapping[str, Tensor], n_heads: int) -> Mapping[str, Tensor]:
    """Pad graphs too small for the sparse kernels with masked, edgeless nodes.

    The head-level pattern has B*N*H rows of K entries; ``sampled_addmm`` corrupts memory when
    a row holds more entries than the matrix has columns (N*H < K: graphs of 1-2 nodes for the
    paper's H = 8, K = 20, e.g. a start in a closet). Padded nodes are masked out of the
    decoder and have no neighbours, so the real nodes' outputs are unchanged.
    """
    b, n, k = obs["neighbors"].shape
    need = -(-k // n_heads)
    if n >= need:
        return obs
    pad = need - n

    def grow(t: Tensor) -> Tensor:
        return torch.cat([t, t.new_zeros((b, pad, *t.shape[2:]))], dim=1)

    out = dict(obs)
    for key in ("node_features", "neighbors", "neighbor_mask", "node_mask"):
        out[key] = grow(obs[key])
    return out


def _gather_rows(nodes: Tensor, idx: Tensor) -> Tensor:
    """nodes (B, N, d), idx (B, ...) -> (B, ..., d)."""
    b, _, d = nodes.shape
    flat = idx.reshape(b, -1)
    out = torch.gather(nodes, 1, flat.unsqueeze(-1).expand(b, flat.shape[1], d))
    return out.view(*idx.shape, d)


# --------------------------------------------------------------------------------------------
# Inference fast path
# --------------------------------------------------------------------------------------------


class _PackedLayer(NamedTuple):
    """One encoder layer's weights in the layout the inference path multiplies with."""

    ln1: tuple[Tensor, Tensor, float]
    q_t: Tensor  # (d, d)
    k_t: Tensor
    v_t: Tensor
    out_t: Tensor
    ln2: tuple[Tensor, Tensor, float]
    fc1_t: Tensor  # (d, ff)
    fc1_b: Tensor
    fc2_t: Tensor  # (ff, d)
    fc2_b: Tensor


def _ln(norm: nn.LayerNorm) -> tuple[Tensor, Tensor, float]:
    return norm.weight.detach(), norm.bias.detach(), norm.eps


def _t(linear: nn.Linear) -> Tensor:
    """``W^T`` materialised once: MKL's sgemm is up to ~1.35x faster with a row-major (in, out)
    right operand than with the transposed view ``F.linear`` hands it (512 -> 128: 198 vs 267 us
    at N = 230)."""
    return linear.weight.detach().t().contiguous()


class _InferenceTrunk:
    """A trunk's weights re-packed for forward passes without autograd, and those passes.

    Same math as the modules (tests compare the logits), fewer and cheaper kernels:

    - Weights are stored transposed (see :func:`_t`); residual additions go into the matmuls'
      accumulators (``addmm_``), biases and ReLU are applied in place. The residual stream is
      one (B*N, d) buffer updated in place. (Q, K and V stay three matmuls: one fused (d, 3d)
      matmul, split into strided per-head views, measured ~2 % slower over the encoder, as the
      sparse kernels then copy q and k to contiguous memory anyway.)
    - The decoder folds W_k into the (single) query and W_v after the attention-weighted sum,
      so no N x d x d key/value projection is computed: ``q_h . (W_k m_j)_h = (W_k,h^T q_h) . m_j``
      and ``sum_j w_hj (W_v m_j)_h = W_v,h (sum_j w_hj m_j)``.
    - The pointer folds W_k into the query the same way: ``(W_k g_j) . (W_q h) = g_j . (W_k^T W_q h)``.
    - The sparse attention writes into the index's scratch buffers (``reuse`` of
      :func:`_sparse_attention`).

    Built lazily by :meth:`_GraphTrunk.inference_trunk` and rebuilt whenever a parameter is
    replaced or changed in place (optimiser steps and ``load_state_dict`` bump ``_version``).
    """

    def __init__(self, trunk: "_GraphTrunk", int8: bool = False):
        cfg = trunk.cfg
        d, heads = cfg.embed_dim, cfg.n_heads
        self.n_heads, self.head_dim = heads, d // heads
        self.scale = 1.0 / math.sqrt(self.head_dim)
        enc, dec = trunk.encoder, trunk.decoder
        self.embed_t, self.embed_b = _t(enc.embed), enc.embed.bias.detach()
        self.layers = [self._pack(layer) for layer in enc.layers]
        #: int8 weights per encoder layer, (q|k|v, fc1, fc2), when the attention's input
        #: projections and the feed-forward block run in int8 (see ``policy.int8``)
        quantized = int8_ops.QuantizedLinear.from_linear
        self.int8_layers = [(quantized(layer.attn.q, layer.attn.k, layer.attn.v),
                             quantized(layer.ff.fc1), quantized(layer.ff.fc2))
                            for layer in enc.layers] if int8 else None
        self.dec_ln1, self.dec_ln2 = _ln(dec.norm1), _ln(dec.norm2)
        self.dec_q_t = _t(dec.q)
        self.dec_k = dec.k.weight.detach().view(heads, self.head_dim, d)  # (H, dh, d)
        self.dec_v_t = dec.v.weight.detach().view(heads, self.head_dim, d).transpose(1, 2).contiguous()
        self.dec_out_t = _t(dec.out)
        self.dec_fc1_t, self.dec_fc1_b = _t(dec.ff.fc1), dec.ff.fc1.bias.detach()
        self.dec_fc2_t, self.dec_fc2_b = _t(dec.ff.fc2), dec.ff.fc2.bias.detach()
        self.project_t, self.project_b = _t(dec.project), dec.project.bias.detach()
        self.pointer: Tensor | None = None
        if isinstance(trunk, PolicyNet):
            # (d, d) with h* @ pointer = W_k^T W_q h*, scaled by 1/sqrt(d) of the compatibility.
            wq, wk = trunk.pointer_q.weight.detach(), trunk.pointer_k.weight.detach()
            self.pointer = (wq.t() @ wk) / math.sqrt(d)

    @staticmethod
    def _pack(layer: "EncoderLayer") -> _PackedLayer:
        att = layer.attn
        return _PackedLayer(
            ln1=_ln(layer.norm1),
            q_t=_t(att.q),
            k_t=_t(att.k),
            v_t=_t(att.v),
            out_t=_t(att.out),
            ln2=_ln(layer.norm2),
            fc1_t=_t(layer.ff.fc1),
            fc1_b=layer.ff.fc1.bias.detach(),
            fc2_t=_t(layer.ff.fc2),
            fc2_b=layer.ff.fc2.bias.detach(),
        )

    def encode(self, features: Tensor, index: NeighbourIndex) -> Tensor:
        """(B, N, 4) -> (B, N, d), as :class:`Encoder`."""
        b, n, _ = features.shape
        x = torch.addmm(self.embed_b, features.reshape(b * n, -1), self.embed_t)
        d = x.shape[1]
        for i, w in enumerate(self.layers):
            # (B*N, d) projections viewed as (B*N*H, dh): row (b*N + i)*H + h, the index's rows.
            if self.int8_layers is not None:
                qkv = int8_ops.norm_projections(x, w.ln1, self.int8_layers[i][0], 3)
                q, k, v = (t.view(-1, self.head_dim) for t in qkv)
            else:
                h = F.layer_norm(x, (d,), *w.ln1[:2], eps=w.ln1[2])
                q, k, v = (torch.mm(h, wt).view(-1, self.head_dim) for wt in (w.q_t, w.k_t, w.v_t))
            o, _ = _sparse_attention(q, k, v, index, self.scale, reuse=True)
            x.addmm_(o.view(b * n, d), w.out_t)
            if self.int8_layers is not None:
                int8_ops.feed_forward_(x, w.ln2, *self.int8_layers[i][1:])
                continue
            h = F.layer_norm(x, (d,), *w.ln2[:2], eps=w.ln2[2])
            # mm + add_ rather than addmm(bias, ...), whose broadcast bias copy into the (B*N, ff)
            # output measured ~2 % slower over the whole encoder.
            x.addmm_(torch.mm(h, w.fc1_t).add_(w.fc1_b).relu_(), w.fc2_t).add_(w.fc2_b)
        return x.view(b, n, d)

    def decode(self, nodes: Tensor, current: Tensor, node_mask: Tensor) -> Tensor:
        """h*c (B, d) for nodes (B, N, d), as :class:`GlobalDecoder`."""
        b, n, d = nodes.shape
        heads, dh = self.n_heads, self.head_dim
        ar = torch.arange(b, device=nodes.device)
        current_h = nodes[ar, current]
        mem = F.layer_norm(nodes, (d,), *self.dec_ln1[:2], eps=self.dec_ln1[2])
        q = torch.mm(mem[ar, current], self.dec_q_t).view(b, heads, dh)  # norm1 is per row
        qk = torch.bmm(q.transpose(0, 1), self.dec_k)  # (H, B, d): W_k,h^T q_h
        scores = torch.bmm(mem, qk.permute(1, 2, 0)).mul_(self.scale)  # (B, N, H)
        scores.masked_fill_(~node_mask.unsqueeze(-1), float("-inf"))
        w = torch.softmax(scores, dim=1)
        pooled = torch.bmm(w.transpose(1, 2), mem)  # (B, H, d)
        attn = torch.bmm(pooled.transpose(0, 1), self.dec_v_t)  # (H, B, dh)
        h = torch.addmm(current_h, attn.transpose(0, 1).reshape(b, d), self.dec_out_t)
        f = F.layer_norm(h, (d,), *self.dec_ln2[:2], eps=self.dec_ln2[2])
        h.addmm_(torch.addmm(self.dec_fc1_b, f, self.dec_fc1_t).relu_(), self.dec_fc2_t).add_(self.dec_fc2_b)
        return torch.addmm(self.project_b, torch.cat([h, current_h], dim=-1), self.project_t)

    def pointer_scores(self, h_star: Tensor, neighbour_h: Tensor) -> Tensor:
        """Compatibilities u (B, K) of :class:`PolicyNet` (before the tanh clipping)."""
        assert self.pointer is not None
        return torch.bmm(neighbour_h, torch.mm(h_star, self.pointer).unsqueeze(-1)).squeeze(-1)


class _GraphTrunk(nn.Module):
    """Encoder + decoder shared (architecturally, not in weights) by actor and critics."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        configure_allocator()  # every process that runs these networks profits (see there)
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.decoder = GlobalDecoder(cfg)
        self.precision = set_precision(self, cfg.precision)
        #: Forward passes without autograd (planner, rollouts, SAC targets) run
        #: :class:`_InferenceTrunk`; False forces the modules' path (tests, benchmarks).
        self.fast_inference = True
        #: The packed path runs the encoder's q/k/v projections and feed-forward blocks in int8
        #: (``policy.int8``): the planner's default where the CPU has VNNI, never training's.
        self.inference_int8 = False
        self._inference: tuple[tuple[Tensor, ...], list[int], bool, _InferenceTrunk] | None = None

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

    def inference_trunk(self) -> _InferenceTrunk | None:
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
        int8 = bool(self.inference_int8)
        if cached is None or cached[2] != int8 or [p._version for p in cached[0]] != cached[1]:
            params = tuple(self.parameters())
            # Normal (not inference-mode) tensors, so that the cache also serves no_grad calls.
            with torch.inference_mode(False), torch.no_grad():
                packed = _InferenceTrunk(self, int8=int8)
                cached = self._inference = (params, [p._version for p in params], int8, packed)
        return cached[3]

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
        self, obs: Mapping[str, Tensor], index: NeighbourIndex | None, fast: _InferenceTrunk | None = None
    ) -> tuple[Tensor, Tensor]:
        """(node features (B, N, d), h*c (B, d)); with ``fast`` through the packed weights."""
        if index is None:
            obs = _pad_tiny_graphs(obs, self.cfg.n_heads)
            index = self.index(obs)
        current = obs["current"].reshape(-1).to(torch.int64)
        node_mask = obs["node_mask"].to(torch.bool)
        features = self.input_features(obs["node_features"])
        if fast is not None:
            nodes = fast.encode(features, index)
            return nodes, fast.decode(nodes, current, node_mask)
        nodes = self.encoder(features, index)
        current_h = _gather_rows(nodes, current.view(-1, 1)).squeeze(1)
        return nodes, self.decoder(nodes, current_h, node_mask)


class PolicyNet(_GraphTrunk):
    """π(a | o): logits (B, K) over the current node's neighbour slots, -inf where invalid."""

    def __init__(self, cfg: NetConfig | None = None, **overrides):
        super().__init__((cfg or NetConfig()).with_(**overrides))
        d = self.cfg.embed_dim
        self.pointer_q = nn.Linear(d, d, bias=False)
        self.pointer_k = nn.Linear(d, d, bias=False)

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
        d = cfg.embed_dim
        self.q_head = nn.Sequential(nn.Linear(2 * d, d), nn.ReLU(), nn.Linear(d, 1))

    def forward(self, obs: Mapping[str, Tensor], index: NeighbourIndex | None = None) -> Tensor:
        nodes, h_star = self.trunk(obs, index, self.inference_trunk())
        action_nodes = obs["action_nodes"].to(torch.int64)
        valid = obs["action_mask"].to(torch.bool)
        h_a = _gather_rows(nodes, action_nodes)  # (B, K, d)
        x = torch.cat([h_star.unsqueeze(1).expand_as(h_a), h_a], dim=-1)
        q = self.q_head(x).squeeze(-1)
        return q.masked_fill(~valid, 0.0)
