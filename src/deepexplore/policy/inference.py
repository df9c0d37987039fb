"""The packed inference copy of a trunk's weights, and the forward passes that use it.

Forward passes without autograd (the planner, rollout workers, SAC's target values) do not
need the modules' differentiable structure, so :class:`InferenceTrunk` runs the same math on
a cached, re-packed copy of the weights: transposed for MKL, decoder and pointer key
projections folded into their query, residuals accumulated in place, attention buffers reused
across layers. ~1.35-1.4x faster for one 200-260-node graph on one core
(``benchmarks/bench_drl.py`` prints both paths). Optionally (the planner's ``int8``, see
:mod:`deepexplore.policy.precision` for when "auto" picks it) each encoder layer's q/k/v
projections and feed-forward block run in int8 (:mod:`deepexplore.policy.int8`).

Why a separate copy rather than faster modules: the tricks above (folded projections,
in-place residuals, shared scratch buffers) break autograd, and training must keep the
modules' path. The networks (:mod:`deepexplore.policy.network`) decide when the copy may be
used and when it is stale (``_GraphTrunk.inference_trunk``); this module only packs and runs.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from deepexplore.policy import int8 as int8_ops
from deepexplore.policy import native
from deepexplore.policy.attention import NeighbourIndex, NeighbourList, _sparse_attention
from deepexplore.policy.layers import Encoder, EncoderLayer, GlobalDecoder


class _PackedLayer(NamedTuple):
    """One encoder layer's weights in the layout the inference path multiplies with."""

    ln1: tuple[Tensor, Tensor, float]
    q_t: Tensor  # (d, d)
    k_t: Tensor
    v_t: Tensor
    qkv_t: Tensor  # (d, 3d): [q_t | k_t | v_t], the compiled kernel's one projection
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


class InferenceTrunk:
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

    Built lazily by ``_GraphTrunk.inference_trunk`` (:mod:`deepexplore.policy.network`) and
    rebuilt whenever a parameter is replaced or changed in place (optimiser steps and
    ``load_state_dict`` bump ``_version``).
    """

    def __init__(self, encoder: Encoder, decoder: GlobalDecoder, *,
                 pointer: tuple[nn.Linear, nn.Linear] | None = None, int8: bool = False, compiled: bool = True):
        """``pointer``: the policy head's (W_q, W_k) layers, None for a critic's trunk; ``int8``:
        the encoder's q/k/v projections and feed-forward blocks in int8; ``compiled``: run the
        compiled CPU kernels where they are available (:attr:`compiled` says whether they are)."""
        d, heads = encoder.embed.out_features, decoder.n_heads
        self.n_heads, self.head_dim = heads, d // heads
        self.scale = 1.0 / math.sqrt(self.head_dim)
        enc, dec = encoder, decoder
        self.embed_t, self.embed_b = _t(enc.embed), enc.embed.bias.detach()
        #: Whether forward passes may run the compiled CPU kernels (:mod:`deepexplore.policy.native`):
        #: weights on the CPU, a head layout the kernel takes, and the kernels built and loaded.
        self.compiled = compiled and enc.embed.weight.device.type == "cpu" and native.supports(heads, self.head_dim)
        self.layers = [self._pack(layer) for layer in enc.layers]
        #: The whole encoder stack as one compiled call (:func:`native.encode_layers`), where
        #: the kernels take its sizes; None otherwise (and for int8).
        self.fused: native.EncoderWeights | None = None
        if self.compiled and not int8 and self.layers and native.EncoderWeights.supports(
                d, self.layers[0].fc1_t.shape[1], heads):
            self.fused = native.EncoderWeights([
                {"ln1_w": w.ln1[0], "ln1_b": w.ln1[1], "ln1_eps": w.ln1[2], "qkv_t": w.qkv_t, "out_t": w.out_t,
                 "ln2_w": w.ln2[0], "ln2_b": w.ln2[1], "ln2_eps": w.ln2[2], "fc1_t": w.fc1_t, "fc1_b": w.fc1_b,
                 "fc2_t": w.fc2_t, "fc2_b": w.fc2_b} for w in self.layers], heads)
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
        if pointer is not None:
            # (d, d) with h* @ pointer = W_k^T W_q h*, scaled by 1/sqrt(d) of the compatibility.
            wq, wk = pointer[0].weight.detach(), pointer[1].weight.detach()
            self.pointer = (wq.t() @ wk) / math.sqrt(d)

    @staticmethod
    def _pack(layer: EncoderLayer) -> _PackedLayer:
        att = layer.attn
        return _PackedLayer(
            ln1=_ln(layer.norm1),
            q_t=_t(att.q),
            k_t=_t(att.k),
            v_t=_t(att.v),
            qkv_t=torch.cat([_t(att.q), _t(att.k), _t(att.v)], dim=1),
            out_t=_t(att.out),
            ln2=_ln(layer.norm2),
            fc1_t=_t(layer.ff.fc1),
            fc1_b=layer.ff.fc1.bias.detach(),
            fc2_t=_t(layer.ff.fc2),
            fc2_b=layer.ff.fc2.bias.detach(),
        )

    def neighbours(self, obs) -> NeighbourList | None:
        """The graph for :meth:`encode`'s compiled path, or None where that path cannot run it
        (kernels unavailable, tensors not CPU float32, more neighbour slots than the kernel takes)."""
        feats = obs["node_features"]
        if (not self.compiled or feats.dtype != torch.float32 or feats.device.type != "cpu"
                or obs["neighbors"].shape[-1] > native.MAX_NEIGHBOURS):
            return None
        return NeighbourList.from_obs(obs)

    def encode(self, features: Tensor, graph: NeighbourIndex | NeighbourList) -> Tensor:
        """(B, N, input_dim) -> (B, N, d), as :class:`Encoder`: through the compiled kernels for a
        :class:`NeighbourList` (from :meth:`neighbours`), through torch's for a :class:`NeighbourIndex`."""
        if isinstance(graph, NeighbourList):
            return self._encode_compiled(features, graph)
        index = graph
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

    def _encode_compiled(self, features: Tensor, graph: NeighbourList) -> Tensor:
        """:meth:`encode` through the compiled kernels: the whole stack in one call
        (:func:`native.encode_layers`) where the sizes allow, else layer by layer with the fused
        attention and LayerNorm kernels between torch's matmuls (int8 too). Either way q, k and v
        come from one (d, 3d) product whose column blocks the attention reads in place, and no
        CSR pattern is built."""
        b, n, _ = features.shape
        x = torch.addmm(self.embed_b, features.reshape(b * n, -1), self.embed_t)
        d = x.shape[1]
        if self.fused is not None:
            return native.encode_layers(x, self.fused, graph.neighbors, graph.mask, check=False).view(b, n, d)
        h = torch.empty_like(x)
        o = torch.empty_like(x)
        for i, w in enumerate(self.layers):
            if self.int8_layers is not None:
                q, k, v = int8_ops.norm_projections(x, w.ln1, self.int8_layers[i][0], 3)
            else:
                native.layer_norm(x, *w.ln1, out=h, check=False)
                qkv = torch.mm(h, w.qkv_t)
                q, k, v = qkv[:, :d], qkv[:, d:2 * d], qkv[:, 2 * d:]
            native.neighbour_attention(q, k, v, graph.neighbors, graph.mask, self.n_heads, self.scale, out=o,
                                       check=False)
            x.addmm_(o, w.out_t)
            if self.int8_layers is not None:
                int8_ops.feed_forward_(x, w.ln2, *self.int8_layers[i][1:])
                continue
            native.layer_norm(x, *w.ln2, out=h, check=False)
            x.addmm_(torch.mm(h, w.fc1_t).add_(w.fc1_b).relu_(), w.fc2_t).add_(w.fc2_b)
        return x.view(b, n, d)

    def decode(self, nodes: Tensor, current: Tensor, node_mask: Tensor) -> Tensor:
        """h*c (B, d) for nodes (B, N, d), as :class:`GlobalDecoder`."""
        b, n, d = nodes.shape
        heads, dh = self.n_heads, self.head_dim
        ar = torch.arange(b, device=nodes.device)
        current_h = nodes[ar, current]
        compiled = (self.compiled and nodes.device.type == "cpu" and nodes.dtype == torch.float32
                    and nodes.is_contiguous())
        if compiled:
            mem = native.layer_norm(nodes.view(b * n, d), *self.dec_ln1, out=torch.empty(b * n, d),
                                    check=False).view(b, n, d)
        else:
            mem = F.layer_norm(nodes, (d,), *self.dec_ln1[:2], eps=self.dec_ln1[2])
        q = torch.mm(mem[ar, current], self.dec_q_t).view(b, heads, dh)  # norm1 is per row
        qk = torch.bmm(q.transpose(0, 1), self.dec_k)  # (H, B, d): W_k,h^T q_h
        if compiled:  # scores, mask, softmax over the nodes and the weighted sum in one pass
            pooled = native.pool_attention(mem, qk.transpose(0, 1).contiguous(), node_mask.contiguous(),
                                           self.scale, check=False)
        else:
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
