"""Int8 matmuls for the planner's forward pass (inference only): each encoder layer's q/k/v
projections and feed-forward block.

Why: the policy's forward pass on one 200-260-node graph is bound by fp32 matrix multiplies
that already run near this CPU's fp32 peak (~170 GFLOP/s on one AVX-512 core); the q/k/v
projections and the two feed-forward matmuls of each layer are most of its FLOPs.
``torch._int_mm`` (oneDNN, AVX512-VNNI) does the same int8 x int8 -> int32 product ~3.5x
faster. What makes or breaks the gain is the quantisation around it: in torch eager,
quantising one (N, 512) activation took ~130 us, more than the matmul saved, so the
element-wise work is done by the fused numba kernels below (LayerNorm included).

Scheme (dynamic, symmetric): weights per output column, scale ``max|W[:, j]| / 127``,
quantised once when the weights are packed; activations per row, scale ``max|x_i| / 127``,
computed at every call, so no calibration data is needed and no input can saturate. The
residual stream, attention, softmax and every other matmul stay fp32. On the shipped model
the logits differ from fp32 by ~1 % (relative, median) and the greedy action is the same at
~99 % of states (``tests/test_int8.py``); ``benchmarks/bench_drl.py`` times both paths.
"""

from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np
import torch
from torch import Tensor

_ABS_MASK = np.int32(0x7FFFFFFF)


@nb.njit(cache=True, fastmath=True, nogil=True, inline="always")
def _quantize_row(x: np.ndarray, bits: np.ndarray, q: np.ndarray, cell: np.ndarray) -> np.float32:
    """q = round(x / s) with s = max|x| / 127 for one row (``bits`` = x viewed as int32); returns s.

    The max runs on the float bits: for |x| the IEEE order is the int order, and an int max
    reduction vectorises where a float one does not (18 against 125 us on (230, 512)).
    ``cell``: a 1-element float32 scratch array, to turn the max's bits back into a float."""
    m = np.int32(0)
    for j in range(bits.shape[0]):
        v = bits[j] & _ABS_MASK
        m = v if v > m else m
    cell.view(np.int32)[0] = m
    absmax = cell[0]
    s = absmax / np.float32(127.0) if absmax > 0 else np.float32(1.0)
    inv = np.float32(1.0) / s
    for j in range(x.shape[0]):
        q[j] = np.int32(np.rint(x[j] * inv))
    return s


@nb.njit(cache=True, fastmath=True, nogil=True)
def _quantize_rows(x: np.ndarray, bits: np.ndarray, q: np.ndarray, scale: np.ndarray) -> None:
    cell = np.empty(1, np.float32)
    for i in range(x.shape[0]):
        scale[i] = _quantize_row(x[i], bits[i], q[i], cell)


@nb.njit(cache=True, fastmath=True, nogil=True)
def _layer_norm_quantize(x: np.ndarray, gamma: np.ndarray, beta: np.ndarray, eps: float, q: np.ndarray,
                         scale: np.ndarray) -> None:
    """q, scale = quantize_rows(layer_norm(x)): a LayerNorm whose output only feeds int8 matmuls,
    fused (it never needs to exist in fp32)."""
    n, c = x.shape
    row = np.empty(c, np.float32)
    bits = row.view(np.int32)
    cell = np.empty(1, np.float32)
    for i in range(n):
        mean = np.float32(0.0)
        for j in range(c):
            mean += x[i, j]
        mean /= c
        var = np.float32(0.0)
        for j in range(c):
            t = x[i, j] - mean
            var += t * t
        inv_std = np.float32(1.0) / np.sqrt(var / c + np.float32(eps))
        for j in range(c):
            row[j] = (x[i, j] - mean) * inv_std * gamma[j] + beta[j]
        scale[i] = _quantize_row(row, bits, q[i], cell)


@nb.njit(cache=True, fastmath=True, nogil=True)
def _dequantize_bias_relu_quantize(acc: np.ndarray, row_scale: np.ndarray, col_scale: np.ndarray,
                                   bias: np.ndarray, q: np.ndarray, scale: np.ndarray) -> None:
    """q, scale = quantize_rows(relu(acc * row_scale * col_scale + bias)), one row at a time in L1."""
    n, c = acc.shape
    row = np.empty(c, np.float32)
    bits = row.view(np.int32)
    cell = np.empty(1, np.float32)
    for i in range(n):
        s = row_scale[i]
        for j in range(c):
            v = np.float32(acc[i, j]) * (s * col_scale[j]) + bias[j]
            row[j] = v if v > 0 else np.float32(0.0)
        scale[i] = _quantize_row(row, bits, q[i], cell)


@nb.njit(cache=True, fastmath=True, nogil=True)
def _dequantize_bias_add(acc: np.ndarray, row_scale: np.ndarray, col_scale: np.ndarray, bias: np.ndarray,
                         out: np.ndarray) -> None:
    n, c = acc.shape
    for i in range(n):
        s = row_scale[i]
        for j in range(c):
            out[i, j] += np.float32(acc[i, j]) * (s * col_scale[j]) + bias[j]


@nb.njit(cache=True, fastmath=True, nogil=True)
def _dequantize_split(acc: np.ndarray, row_scale: np.ndarray, col_scale: np.ndarray, out: np.ndarray) -> None:
    """out[p, i, :] = (acc * row_scale * col_scale)[i, p*d:(p+1)*d] for out (P, N, d)."""
    parts, n, d = out.shape
    for i in range(n):
        s = row_scale[i]
        for p in range(parts):
            for j in range(d):
                out[p, i, j] = np.float32(acc[i, p * d + j]) * (s * col_scale[p * d + j])


class QuantizedLinear(NamedTuple):
    """An fp32 ``Linear`` as int8 weights (in, out) with per-output-column scales."""

    weight: Tensor  # (in, out) int8, contiguous
    scale: np.ndarray  # (out,) float32
    bias: np.ndarray  # (out,) float32

    @classmethod
    def from_linear(cls, *linears: torch.nn.Linear) -> "QuantizedLinear":
        """One Linear, or several with the same input whose outputs are concatenated."""
        w = torch.cat([m.weight.detach().float() for m in linears]).t()  # (in, out)
        scale = w.abs().amax(dim=0).clamp_min(1e-12) / 127.0
        q = torch.round(w / scale).clamp_(-127, 127).to(torch.int8).contiguous()
        bias = torch.cat([m.bias.detach().float() if m.bias is not None else torch.zeros(m.out_features)
                          for m in linears])
        return cls(q, scale.numpy().astype(np.float32), bias.numpy().astype(np.float32).copy())


def quantize_rows(x: Tensor) -> tuple[Tensor, np.ndarray]:
    """(int8 (N, C), per-row scales (N,)) of a contiguous fp32 (N, C) tensor."""
    xn = x.numpy()
    q = torch.empty(xn.shape, dtype=torch.int8)
    scale = np.empty(xn.shape[0], np.float32)
    _quantize_rows(xn, xn.view(np.int32), q.numpy(), scale)
    return q, scale


def _layer_norm_quantized(x: Tensor, norm: tuple[Tensor, Tensor, float]) -> tuple[Tensor, np.ndarray]:
    """:func:`quantize_rows` of ``layer_norm(x)``; ``norm`` is the LayerNorm's (weight, bias, eps)."""
    xn = x.numpy()
    q = torch.empty(xn.shape, dtype=torch.int8)
    s = np.empty(xn.shape[0], np.float32)
    _layer_norm_quantize(xn, norm[0].numpy(), norm[1].numpy(), norm[2], q.numpy(), s)
    return q, s


def feed_forward_(x: Tensor, norm: tuple[Tensor, Tensor, float], fc1: QuantizedLinear,
                  fc2: QuantizedLinear) -> Tensor:
    """``x += fc2(relu(fc1(layer_norm(x))))`` with int8 matmuls; x contiguous fp32 (N, d),
    ``norm`` the LayerNorm's (weight, bias, eps). Returns x."""
    xn = x.numpy()
    q, s = _layer_norm_quantized(x, norm)
    hidden_q = torch.empty(xn.shape[0], fc1.weight.shape[1], dtype=torch.int8)
    hidden_s = np.empty(xn.shape[0], np.float32)
    _dequantize_bias_relu_quantize(torch._int_mm(q, fc1.weight).numpy(), s, fc1.scale, fc1.bias,
                                   hidden_q.numpy(), hidden_s)
    _dequantize_bias_add(torch._int_mm(hidden_q, fc2.weight).numpy(), hidden_s, fc2.scale, fc2.bias, xn)
    return x


def norm_projections(x: Tensor, norm: tuple[Tensor, Tensor, float], weight: QuantizedLinear, parts: int) -> Tensor:
    """(parts, N, d) fp32: layer_norm(x) @ [W_1 | ... | W_parts] (no bias), each part contiguous."""
    q, s = _layer_norm_quantized(x, norm)
    out = torch.empty(parts, x.shape[0], weight.weight.shape[1] // parts, dtype=torch.float32)
    _dequantize_split(torch._int_mm(q, weight.weight).numpy(), s, weight.scale, out.numpy())
    return out
