"""Compiled CPU kernels for the policy's inference path: the whole encoder stack in one call
(:func:`encode_layers`, on weights packed by :class:`EncoderWeights`), and its parts on their
own: fused neighbour attention, LayerNorm, the packed matrix product (:func:`gemm`), and the
decoder's pooling.

The C source (``csrc/inference_kernels.c``, which says why it is C) is compiled on first use
with the machine's C compiler for the CPU at hand (``-march=native``), cached, and loaded
with ctypes. Nothing is compiled at install time and no compiler is required: where none is
found, or the build fails, :func:`available` is False, one warning names the reason, and the
networks run torch's sparse kernels instead (same results, slower). Only forward passes
without autograd on CPU float32 tensors use these kernels (see
:class:`~deepexplore.policy.inference.InferenceTrunk`); training's differentiable path never
does.

Settings (environment):

- ``DEEPEXPLORE_NATIVE=0``: never build or load the kernels (the torch path runs).
- ``DEEPEXPLORE_NATIVE_CACHE``: where built libraries are kept (default
  ``$XDG_CACHE_HOME/deepexplore/native``, else ``~/.cache/deepexplore/native``).
- ``CC``: the compiler (default: the first of ``cc``, ``gcc``, ``clang`` on the PATH).
- ``DEEPEXPLORE_NATIVE_ARCH``: the ``-march`` to build for (default ``native``).

A library's file name is a hash of the source, the compiler's version, the flags and the
CPU's model and feature flags, so a machine with another CPU (or a changed source) builds
its own, and one built for another CPU is never loaded. Builds write a temporary file and
rename it, so processes that start together (Ray workers) cannot load a half-written one.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import warnings
from pathlib import Path

import torch
from torch import Tensor

SOURCE = Path(__file__).with_name("csrc") / "inference_kernels.c"
FLAGS = ("-O3", "-std=gnu11", "-fno-math-errno", "-fno-trapping-math", "-fPIC", "-shared", "-Wno-psabi")


def arch_flag() -> str:
    """``-march=$DEEPEXPLORE_NATIVE_ARCH`` (default ``native``: the CPU at hand); e.g. ``haswell``
    builds the AVX2 code that a CPU without AVX-512 would run, to measure it on one with it."""
    return f"-march={os.environ.get('DEEPEXPLORE_NATIVE_ARCH', 'native').strip() or 'native'}"


#: The kernels' size limits (``inference_kernels.c`` checks them too).
MAX_NEIGHBOURS = 64
MAX_HEADS = 16
MAX_HEAD_DIM = 64
MAX_LAYER_NORM = 1024

_P = ctypes.c_void_p
_I = ctypes.c_int64
_F = ctypes.c_float


class _State:
    lib: ctypes.CDLL | None = None
    checked = False
    reason = ""


def _cache_dir() -> Path:
    if os.environ.get("DEEPEXPLORE_NATIVE_CACHE"):
        return Path(os.environ["DEEPEXPLORE_NATIVE_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "deepexplore" / "native"


def _compiler() -> str | None:
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc) or cc
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _cpu_signature() -> str:
    """The CPU's model and feature flags (what -march=native compiles for)."""
    sig = [platform.machine()]
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key = line.split(":", 1)[0].strip()
                if key in ("model name", "flags", "Features", "CPU part"):
                    sig.append(line.strip())
                if line.strip() == "":  # the first processor's block is enough
                    break
    except OSError:
        sig.append(platform.processor())
    return "\n".join(sig)


def library_path(cc: str) -> Path:
    """Where the library for this source, compiler, flags and CPU is (or will be) cached."""
    try:
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        version = ""
    h = hashlib.sha256()
    for part in (SOURCE.read_bytes(), cc.encode(), version.encode(), " ".join((*FLAGS, arch_flag())).encode(),
                 _cpu_signature().encode()):
        h.update(part)
        h.update(b"\0")
    return _cache_dir() / f"inference_kernels-{h.hexdigest()[:20]}.so"


def _build(cc: str, target: Path) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f"{target.stem}.{os.getpid()}.tmp")
    try:
        proc = subprocess.run([cc, *FLAGS, arch_flag(), str(SOURCE), "-o", str(tmp)], capture_output=True, text=True,
                              timeout=300)
        if proc.returncode != 0:
            raise RuntimeError(f"{Path(cc).name} failed: {proc.stderr.strip()[-600:]}")
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def _load() -> ctypes.CDLL:
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (looked for $CC, cc, gcc, clang)")
    path = library_path(cc)
    if not path.exists():
        _build(cc, path)
    lib = ctypes.CDLL(str(path))
    lib.neighbour_attention.argtypes = [_P, _I, _P, _I, _P, _I, _P, _P, _I, _I, _I, _I, _F, _P, _I]
    lib.neighbour_attention.restype = ctypes.c_int
    lib.layer_norm.argtypes = [_P, _I, _P, _P, _I, _I, _F, _P, _I]
    lib.layer_norm.restype = ctypes.c_int
    lib.pool_attention.argtypes = [_P, _P, _P, _I, _I, _I, _I, _F, _P, _P]
    lib.pool_attention.restype = ctypes.c_int
    lib.panel_width.argtypes = []
    lib.panel_width.restype = ctypes.c_int
    lib.gemm_packed.argtypes = [_P, _I, _I, _I, _P, _I, _P, ctypes.c_int, ctypes.c_int, _P, _I]
    lib.gemm_packed.restype = ctypes.c_int
    lib.encode_layers.argtypes = [_P, _I, _I, _I, _I, _P, _P, _P, _P, _I, _I, _F, _P]
    lib.encode_layers.restype = ctypes.c_int
    lib.neighbour_attention_backward.argtypes = [_P, _I, _P, _I, _P, _I, _P, _P, _I, _I, _I, _I, _F, _P, _I, _P, _I,
                                                 _P, _I, _P, _I]
    lib.neighbour_attention_backward.restype = ctypes.c_int
    return lib


def available() -> bool:
    """True when the compiled kernels are loaded (built on the first call if needed)."""
    if not _State.checked:
        _State.checked = True
        if os.environ.get("DEEPEXPLORE_NATIVE", "1").strip().lower() in ("0", "false", "no", "off"):
            _State.reason = "DEEPEXPLORE_NATIVE=0"
            return False
        try:
            _State.lib = _load()
        except (OSError, RuntimeError, subprocess.SubprocessError) as err:
            _State.reason = str(err)
            warnings.warn(
                f"deepexplore: the compiled inference kernels are unavailable ({err}); the policy runs "
                "torch's sparse kernels instead (same results, a slower forward pass). Install a C compiler "
                "(gcc or clang), or set DEEPEXPLORE_NATIVE=0 to choose the torch path and silence this.",
                RuntimeWarning, stacklevel=2)
    return _State.lib is not None


def unavailable_reason() -> str:
    """Why :func:`available` is False ('' when it is True or was not asked yet)."""
    return _State.reason


def supports(n_heads: int, head_dim: int) -> bool:
    """Whether the attention kernel handles this head layout (and the kernels are available)."""
    return (0 < n_heads <= MAX_HEADS and head_dim % 16 == 0 and 0 < head_dim <= MAX_HEAD_DIM
            and available())


def _rows(t: Tensor, name: str) -> int:
    if t.dtype != torch.float32 or t.device.type != "cpu" or t.dim() != 2 or t.stride(1) != 1:
        raise ValueError(f"{name} must be a 2-D float32 CPU tensor with contiguous rows, got "
                         f"{t.dtype} {t.device} shape {tuple(t.shape)} strides {t.stride()}")
    return t.stride(0)


def _check_graph(neighbors: Tensor, mask: Tensor, n: int) -> None:
    if (neighbors.dtype != torch.int32 or mask.dtype != torch.bool or neighbors.shape != mask.shape
            or neighbors.dim() != 2 or neighbors.shape[0] != n or not neighbors.is_contiguous()
            or not mask.is_contiguous()):
        raise ValueError(f"neighbors and mask must be contiguous ({n}, K) int32 and bool, got {neighbors.dtype} "
                         f"{tuple(neighbors.shape)} and {mask.dtype} {tuple(mask.shape)}")


def neighbour_attention(q: Tensor, k: Tensor, v: Tensor, neighbors: Tensor, mask: Tensor, n_heads: int,
                        scale: float, out: Tensor | None = None, check: bool = True) -> Tensor:
    """out (n, d): per head, softmax over node i's real neighbours of ``q_i . k_j * scale``, times v_j.

    ``q``, ``k``, ``v``: (n, d) float32 rows, d = n_heads * head_dim (column blocks of one
    fused projection are fine); ``neighbors`` (n, K) int32 row indices, ``mask`` (n, K) bool,
    True at real slots. A row without a real neighbour returns its own v (as
    :func:`~deepexplore.policy.attention.neighbour_attention`, which this equals to float32
    rounding). No autograd. ``check=False`` skips the argument checks (~10 us a call), for
    callers that built the arguments themselves (``InferenceTrunk``).
    """
    n, d = q.shape
    if not check:
        _State.lib.neighbour_attention(q.data_ptr(), q.stride(0), k.data_ptr(), k.stride(0), v.data_ptr(),
                                       v.stride(0), neighbors.data_ptr(), mask.data_ptr(), n, neighbors.shape[1],
                                       n_heads, d // n_heads, scale, out.data_ptr(), out.stride(0))
        return out
    ldq, ldk, ldv = _rows(q, "q"), _rows(k, "k"), _rows(v, "v")
    if k.shape != q.shape or v.shape != q.shape:
        raise ValueError(f"q, k and v must have one shape, got {tuple(q.shape)}, {tuple(k.shape)}, {tuple(v.shape)}")
    _check_graph(neighbors, mask, n)
    if out is None:
        out = torch.empty(n, d, dtype=torch.float32)
    ldo = _rows(out, "out")
    lib = _State.lib if available() else None
    if lib is None:
        raise RuntimeError(f"the compiled kernels are unavailable: {unavailable_reason()}")
    status = lib.neighbour_attention(q.data_ptr(), ldq, k.data_ptr(), ldk, v.data_ptr(), ldv, neighbors.data_ptr(),
                                     mask.data_ptr(), n, neighbors.shape[1], n_heads, d // n_heads, float(scale),
                                     out.data_ptr(), ldo)
    if status != 0:
        raise ValueError(f"the attention kernel takes head_dim a multiple of 16 up to {MAX_HEAD_DIM}, up to "
                         f"{MAX_HEADS} heads and {MAX_NEIGHBOURS} neighbour slots; got d={d}, heads={n_heads}, "
                         f"K={neighbors.shape[1]}")
    return out


def neighbour_attention_backward(q: Tensor, k: Tensor, v: Tensor, neighbors: Tensor, mask: Tensor, n_heads: int,
                                 scale: float, grad_out: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(grad q, grad k, grad v) of :func:`neighbour_attention` for its output's gradient
    ``grad_out`` (n, d), same arguments; the softmax weights are recomputed from q and k."""
    n, d = q.shape
    for name, t in (("q", q), ("k", k), ("v", v), ("grad_out", grad_out)):
        if t.shape != (n, d):
            raise ValueError(f"{name} must be ({n}, {d}), got {tuple(t.shape)}")
        _rows(t, name)
    _check_graph(neighbors, mask, n)
    if not available():
        raise RuntimeError(f"the compiled kernels are unavailable: {unavailable_reason()}")
    gq = torch.empty(n, d, dtype=torch.float32)
    gk = torch.zeros(n, d, dtype=torch.float32)
    gv = torch.zeros(n, d, dtype=torch.float32)
    status = _State.lib.neighbour_attention_backward(
        q.data_ptr(), q.stride(0), k.data_ptr(), k.stride(0), v.data_ptr(), v.stride(0), neighbors.data_ptr(),
        mask.data_ptr(), n, neighbors.shape[1], n_heads, d // n_heads, float(scale), grad_out.data_ptr(),
        grad_out.stride(0), gq.data_ptr(), d, gk.data_ptr(), d, gv.data_ptr(), d)
    if status != 0:
        raise ValueError(f"the attention kernel takes head_dim a multiple of 16 up to {MAX_HEAD_DIM}, up to "
                         f"{MAX_HEADS} heads and {MAX_NEIGHBOURS} neighbour slots; got d={d}, heads={n_heads}, "
                         f"K={neighbors.shape[1]}")
    return gq, gk, gv


def layer_norm(x: Tensor, weight: Tensor, bias: Tensor, eps: float, out: Tensor | None = None,
               check: bool = True) -> Tensor:
    """LayerNorm over the rows of ``x`` (n, d), d a multiple of 16 (``F.layer_norm``'s math);
    ``check=False`` as for :func:`neighbour_attention`."""
    n, d = x.shape
    if not check:
        _State.lib.layer_norm(x.data_ptr(), x.stride(0), weight.data_ptr(), bias.data_ptr(), n, d, eps,
                              out.data_ptr(), out.stride(0))
        return out
    ldx = _rows(x, "x")
    if out is None:
        out = torch.empty(n, d, dtype=torch.float32)
    lib = _State.lib if available() else None
    if lib is None:
        raise RuntimeError(f"the compiled kernels are unavailable: {unavailable_reason()}")
    if not (weight.is_contiguous() and bias.is_contiguous()) or weight.numel() != d or bias.numel() != d:
        raise ValueError(f"weight and bias must be contiguous with {d} entries")
    if lib.layer_norm(x.data_ptr(), ldx, weight.data_ptr(), bias.data_ptr(), n, d, float(eps),
                      out.data_ptr(), _rows(out, "out")) != 0:
        raise ValueError(f"the LayerNorm kernel takes d a multiple of 16 up to {MAX_LAYER_NORM}, got {d}")
    return out


def pool_attention(mem: Tensor, qk: Tensor, node_mask: Tensor, scale: float, check: bool = True) -> Tensor:
    """(B, H, d): per graph b and head h, ``sum_n softmax_n(mem[b, n] . qk[b, h] * scale) mem[b, n]``
    over the real nodes (``node_mask`` (B, N) bool) of ``mem`` (B, N, d) contiguous; ``qk``
    (B, H, d) contiguous. The global decoder's attention with its key projection folded into
    the query (``InferenceTrunk.decode``). A graph without a real node gets zeros; ``check``
    as for :func:`neighbour_attention`."""
    b, n, d = mem.shape
    heads = qk.shape[1]
    if check:
        for name, t in (("mem", mem), ("qk", qk)):
            if t.dtype != torch.float32 or t.device.type != "cpu" or not t.is_contiguous():
                raise ValueError(f"{name} must be a contiguous float32 CPU tensor")
        if qk.shape != (b, heads, d) or node_mask.shape != (b, n) or node_mask.dtype != torch.bool:
            raise ValueError(f"qk must be ({b}, H, {d}) and node_mask ({b}, {n}) bool, got {tuple(qk.shape)} and "
                             f"{tuple(node_mask.shape)} {node_mask.dtype}")
        if not available():
            raise RuntimeError(f"the compiled kernels are unavailable: {unavailable_reason()}")
        node_mask = node_mask.contiguous()
    out = torch.empty(b, heads, d, dtype=torch.float32)
    scores = torch.empty(n, heads, dtype=torch.float32)
    if _State.lib.pool_attention(mem.data_ptr(), qk.data_ptr(), node_mask.data_ptr(), b, n, d, heads, float(scale),
                                 scores.data_ptr(), out.data_ptr()) != 0:
        raise ValueError(f"the pooling kernel takes d a multiple of 16 up to {MAX_LAYER_NORM} and up to "
                         f"{MAX_HEADS} heads; got d={d}, heads={heads}")
    return out


def panel_width() -> int:
    """The column count of one packed-weight panel (:func:`pack_panels`): 16 floats where the
    kernels were built with 8-float vectors (AVX2), 32 with AVX-512."""
    if not available():
        raise RuntimeError(f"the compiled kernels are unavailable: {unavailable_reason()}")
    return int(_State.lib.panel_width())


def pack_panels(w_t: Tensor) -> Tensor:
    """A (k, m) right operand packed for :func:`gemm` and :class:`EncoderWeights`: (m / NR, k, NR),
    panel p holding columns [p NR, (p + 1) NR) row after row (NR = :func:`panel_width`)."""
    k, m = w_t.shape
    nr = panel_width()
    if m % nr:
        raise ValueError(f"the packed product takes a multiple of {nr} output columns, got {m}")
    return w_t.detach().to(torch.float32).reshape(k, m // nr, nr).permute(1, 0, 2).contiguous()


def gemm(a: Tensor, packed: Tensor, bias: Tensor | None = None, relu: bool = False, out: Tensor | None = None,
         accumulate: bool = False) -> Tensor:
    """``a @ W`` (+ ``bias``, then ReLU if ``relu``) for W packed by :func:`pack_panels`, written
    to ``out`` (n, m), or added to it with ``accumulate`` (the residual stream's update)."""
    n, k = a.shape
    panels, pk, nr = packed.shape
    lda = _rows(a, "a")
    if pk != k or nr != panel_width() or not packed.is_contiguous() or packed.dtype != torch.float32:
        raise ValueError(f"packed must be pack_panels of a ({k}, m) float32 weight, got shape {tuple(packed.shape)}")
    m = panels * nr
    if bias is not None and (bias.numel() != m or not bias.is_contiguous() or bias.dtype != torch.float32):
        raise ValueError(f"bias must be {m} contiguous float32 values")
    if out is None:
        if accumulate:
            raise ValueError("accumulate=True adds to out, so out is required")
        out = torch.empty(n, m, dtype=torch.float32)
    if tuple(out.shape) != (n, m):
        raise ValueError(f"out must be ({n}, {m}), got {tuple(out.shape)}")
    _State.lib.gemm_packed(a.data_ptr(), lda, n, k, packed.data_ptr(), m, bias.data_ptr() if bias is not None else None,
                           int(relu), int(accumulate), out.data_ptr(), _rows(out, "out"))
    return out


class EncoderWeights:
    """Encoder layers' weights packed for :func:`encode_layers`: the products' weights as panels
    (:func:`pack_panels`) and the pointer table the C side walks (10 per layer), kept together
    so that the tensors outlive the table."""

    def __init__(self, layers: list[dict[str, Tensor | float]], n_heads: int):
        """``layers``: per layer ``ln1_w``, ``ln1_b``, ``ln1_eps``, ``qkv_t`` (d, 3d: [W_q^T | W_k^T |
        W_v^T]), ``out_t`` (d, d), ``ln2_w``, ``ln2_b``, ``ln2_eps``, ``fc1_t`` (d, ff), ``fc1_b``,
        ``fc2_t`` (ff, d), ``fc2_b``."""
        if not layers:
            raise ValueError("an encoder needs at least one layer")
        self.d, self.ff = layers[0]["fc1_t"].shape
        self.n_layers, self.n_heads = len(layers), n_heads
        self.scale = 1.0 / float(self.d // n_heads) ** 0.5
        keep: list[Tensor] = []
        pointers, eps = [], []
        for w in layers:
            vectors = {name: w[name].detach().to(torch.float32).contiguous()
                       for name in ("ln1_w", "ln1_b", "ln2_w", "ln2_b", "fc1_b", "fc2_b")}
            packed = [vectors["ln1_w"], vectors["ln1_b"], pack_panels(w["qkv_t"]), pack_panels(w["out_t"]),
                      vectors["ln2_w"], vectors["ln2_b"], pack_panels(w["fc1_t"]), vectors["fc1_b"],
                      pack_panels(w["fc2_t"]), vectors["fc2_b"]]
            keep.extend(packed)
            pointers.extend(t.data_ptr() for t in packed)
            eps.extend((float(w["ln1_eps"]), float(w["ln2_eps"])))
        self._tensors = keep
        self._pointers = (ctypes.c_void_p * len(pointers))(*pointers)
        self._eps = (ctypes.c_float * len(eps))(*eps)

    @staticmethod
    def supports(d: int, ff: int, n_heads: int) -> bool:
        """Whether :func:`encode_layers` takes this size (and the kernels are available)."""
        return (supports(n_heads, d // n_heads) and d == n_heads * (d // n_heads)
                and d % panel_width() == 0 and ff % panel_width() == 0 and d <= MAX_LAYER_NORM)


def encode_layers(x: Tensor, weights: EncoderWeights, neighbors: Tensor, mask: Tensor, check: bool = True) -> Tensor:
    """All encoder layers on the residual stream ``x`` (n, d) contiguous float32, in place, in one
    call: per layer ``x += attention(LN1(x) W_qkv) W_out`` over the neighbour lists (as
    :func:`neighbour_attention`'s ``neighbors``/``mask``), then ``x += ReLU(LN2(x) W1 + b1) W2 + b2``.
    ``check=False`` as for :func:`neighbour_attention`. Returns ``x``."""
    n = x.shape[0]
    if check:
        if x.dtype != torch.float32 or not x.is_contiguous() or x.dim() != 2 or x.shape[1] != weights.d:
            raise ValueError(f"x must be a contiguous (n, {weights.d}) float32 tensor, got {x.dtype} "
                             f"{tuple(x.shape)}")
        _check_graph(neighbors, mask, n)
        if n and (int(neighbors.min()) < 0 or int(neighbors.max()) >= n):
            raise ValueError(f"neighbour indices must lie in [0, {n})")
    scratch = torch.empty(n * (5 * weights.d + weights.ff), dtype=torch.float32)
    status = _State.lib.encode_layers(x.data_ptr(), n, weights.d, weights.ff, weights.n_layers, weights._pointers,
                                      weights._eps, neighbors.data_ptr(), mask.data_ptr(), neighbors.shape[1],
                                      weights.n_heads, weights.scale, scratch.data_ptr())
    if status != 0:
        raise ValueError(f"the encoder kernel takes d and ff multiples of {panel_width()}, head_dim a multiple of "
                         f"16 up to {MAX_HEAD_DIM}, up to {MAX_HEADS} heads and {MAX_NEIGHBOURS} neighbour slots; got "
                         f"d={weights.d}, ff={weights.ff}, heads={weights.n_heads}, K={neighbors.shape[1]}")
    return x
