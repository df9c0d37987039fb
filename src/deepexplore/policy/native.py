"""Compiled CPU kernels for the policy's inference path: fused neighbour attention, the decoder's
pooling and LayerNorm.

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
    if neighbors.dtype != torch.int32 or mask.dtype != torch.bool or not (neighbors.is_contiguous()
                                                                           and mask.is_contiguous()):
        raise ValueError("neighbors must be contiguous int32 and mask contiguous bool")
    if neighbors.shape != mask.shape or neighbors.dim() != 2 or neighbors.shape[0] != n:
        raise ValueError(f"neighbors and mask must be ({n}, K), got {tuple(neighbors.shape)} and {tuple(mask.shape)}")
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
