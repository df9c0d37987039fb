"""Neighbour-only sparse attention: every node attends to its graph neighbours and nothing else.

This is the paper's edge mask ``M`` (§IV-B) computed without ever forming the N x N mask. Per
head h, the attention over neighbours is a sparse matrix ``W_h`` (row i has the K entries
``w_ij`` at columns ``neighbors[i, j]``). Interleaving the heads node-major gives one CSR
matrix with B*N*H rows and exactly K entries per row (:class:`NeighbourIndex`), whose rows
are those of the (B*N, d) q/k/v projections viewed as (B*N*H, d/H), so

- scores are an SDDMM (``torch.sparse.sampled_addmm``: q_i.k_j only at the graph's edges,
  with the padded slots' -inf bias as its input),
- the output is an SpMM (CSR @ dense, MKL),
- the backward pass is written by hand (:class:`_NeighbourAttentionFn`) with the same two
  kernels and the transposed pattern, computed once per batch and shared by the 6 layers.

Why built this way: nothing of size B*N*K*d is ever materialised. Gathering K neighbour keys
and values for each node (B*N*K*d floats, 170 MB per tensor at B=64, N=260) is memory-bound
on a CPU: the gathered weighted sum alone took ~180 ms against 9 ms for the SpMM (B=64,
N=260), and a gather-based layer for one N=260 graph took ~1.2 ms against 0.35 ms; cost and
memory stay ~N*K, not N^2, so large graphs stay cheap.
Padded neighbour slots point at the node itself with weight exactly 0; a row without any
real neighbour (a padded node) attends to itself so that its softmax stays finite.
:func:`dense_masked_attention` is the dense reference the tests compare against.

The module path (:class:`NeighbourAttention`, differentiable) and the packed inference path
(:mod:`deepexplore.policy.inference`) share the forward kernel :func:`_sparse_attention`; on
CPU the inference path runs the fused compiled kernel of :mod:`deepexplore.policy.native`
instead, on a :class:`NeighbourList`, where it is available (the tests compare the two).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping

import torch
from torch import Tensor, nn

from deepexplore.policy import native
from deepexplore.policy.precision import MixedLinear

# torch warns once per process that sparse CSR support is "beta"; the ops used here
# (CSR @ dense, sampled_addmm) are tested against a dense reference in the test suite.
warnings.filterwarnings("ignore", message=".*Sparse CSR tensor support is in beta.*")
warnings.filterwarnings("ignore", message=".*Sparse invariant checks are implicitly disabled.*")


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
        attention output before the next layer runs
        (:class:`~deepexplore.policy.inference.InferenceTrunk`).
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


class NeighbourList:
    """A batch's neighbour graph as the fused CPU kernel reads it (:mod:`deepexplore.policy.native`).

    ``neighbors`` (B*N, K) int32 rows of the flattened batch (graph b's node j is row b*N + j),
    ``mask`` (B*N, K) bool, True at real slots. The same support as :class:`NeighbourIndex`
    (padded slots ignored, a row without real neighbours attends to itself), without the
    head-level CSR pattern, whose construction alone costs ~0.25 ms for one 230-node graph.
    """

    def __init__(self, neighbors: Tensor, neighbor_mask: Tensor):
        if neighbors.dim() != 3:
            raise ValueError(f"neighbors must be (B, N, K), got {tuple(neighbors.shape)}")
        b, n, k = neighbors.shape
        self.batch, self.nodes, self.k = b, n, k
        flat = neighbors.reshape(b * n, k)
        if b > 1:
            flat = flat + (torch.arange(b, dtype=flat.dtype) * n).repeat_interleave(n).view(b * n, 1)
        self.neighbors = flat.to(torch.int32).contiguous()
        self.mask = neighbor_mask.reshape(b * n, k).to(torch.bool).contiguous()

    @classmethod
    def from_obs(cls, obs: Mapping[str, Tensor]) -> "NeighbourList":
        return cls(obs["neighbors"], obs["neighbor_mask"])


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


class _CompiledNeighbourAttentionFn(torch.autograd.Function):
    """The same attention through the compiled kernels (:mod:`deepexplore.policy.native`), forward
    and backward; q, k, v (B*N, d) float32 CPU, heads contiguous within a row."""

    @staticmethod
    def forward(ctx, q: Tensor, k: Tensor, v: Tensor, graph: NeighbourList, n_heads: int, scale: float) -> Tensor:
        out = native.neighbour_attention(q, k, v, graph.neighbors, graph.mask, n_heads, scale)
        ctx.save_for_backward(q, k, v)
        ctx.graph, ctx.n_heads, ctx.scale = graph, n_heads, scale
        return out

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        q, k, v = ctx.saved_tensors
        graph: NeighbourList = ctx.graph
        gq, gk, gv = native.neighbour_attention_backward(q, k, v, graph.neighbors, graph.mask, ctx.n_heads, ctx.scale,
                                                         grad_out.contiguous())
        return gq, gk, gv, None, None, None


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

    def forward(self, x: Tensor, index: NeighbourIndex | NeighbourList) -> Tensor:
        """``index``: torch's sparse kernels run on a :class:`NeighbourIndex`, the compiled ones
        (float32 on the CPU, a head layout ``native.supports``) on a :class:`NeighbourList`."""
        b, n, d = x.shape
        if isinstance(index, NeighbourList):
            q, k, v = (proj(x).view(b * n, d) for proj in (self.q, self.k, self.v))
            o = _CompiledNeighbourAttentionFn.apply(q, k, v, index, self.n_heads, 1.0 / math.sqrt(self.head_dim))
            return self.out(o.view(b, n, d))
        rows, dh = b * n * self.n_heads, self.head_dim
        if self.q.compute_dtype is not None:
            x = x.to(self.q.compute_dtype)  # cast once for the three projections
        q = self.q(x).view(rows, dh)
        k = self.k(x).view(rows, dh)
        v = self.v(x).view(rows, dh)
        o = neighbour_attention(q, k, v, index, 1.0 / math.sqrt(dh))
        return self.out(o.view(b, n, d))


def pad_tiny_graphs(obs: Mapping[str, Tensor], n_heads: int) -> Mapping[str, Tensor]:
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
