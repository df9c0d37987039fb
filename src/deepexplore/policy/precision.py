"""Compute precision of the policy and critic networks: what ``"auto"`` means, and bf16 layers.

One definition of ``precision="auto"``, for every caller: *the fastest exact-enough path this
CPU has for the job*. The job has to be named, because the fast paths are not
interchangeable: int8 (:mod:`deepexplore.policy.int8`) has no backward pass and exists only
in the packed inference copy of the weights, and bf16 runs only in the modules' path (the
packed copy is fp32). So :func:`resolve_precision` maps ``(precision, job)`` by this table::

    job        explicit choices   "auto"                                    callers
    training   fp32, bf16         bf16 where the CPU has AMX tiles, else    NetConfig, SAC,
                                  fp32                                      the learner
    inference  fp32, int8         int8 where the CPU has AVX512-VNNI, else  DRLPlanner
                                  fp32

Why those thresholds: bf16 matmuls are ~8x fp32 with AMX tiles, but emulated and ~3x
*slower* than fp32 on CPUs without AMX/AVX512-BF16, so "auto" asks for AMX; int8 matmuls
(``torch._int_mm``, oneDNN) are ~3.5x fp32 with VNNI. "Exact enough": bf16 keeps fp32 master
weights, residual stream, LayerNorm, softmax and the sparse attention; int8 keeps the logits
within ~1 % of fp32 and the greedy action at ~99 % of states (``tests/test_int8.py``).
"fp32" is every job's exact path and the default of ``NetConfig``.

bf16 itself is :class:`MixedLinear`: the big Linear layers (attention in/out projections,
feed-forward) compute in bfloat16 when switched by :func:`set_precision`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

#: What a network's modules can be set to (``NetConfig.precision``, ``SACConfig.precision``).
Precision = Literal["fp32", "bf16", "auto"]
#: What the planner's packed inference path can be set to (``DRLPlanner(precision=...)``).
InferencePrecision = Literal["fp32", "int8", "auto"]
#: A resolved precision: no ``"auto"`` left.
Resolved = Literal["fp32", "bf16", "int8"]


def _cpu_has(probe: str) -> bool:
    try:
        return bool(getattr(torch.cpu, probe)())
    except Exception:  # pragma: no cover - builds without the probe
        return False


@dataclass(frozen=True)
class _Job:
    """One row of the table in the module docstring."""

    explicit: tuple[str, ...]
    fast: Resolved
    cpu_probe: str  # the torch.cpu function that says whether ``fast`` pays on this CPU
    error: str      # the ValueError's message, with {precision!r} for the rejected value


_JOBS: dict[bool, _Job] = {
    False: _Job(("fp32", "bf16"), "bf16", "_is_amx_tile_supported",
                "precision must be 'fp32', 'bf16' or 'auto', not {precision!r}"),
    # The planner is the only inference job with a precision choice (rollouts and SAC targets
    # run the packed path in fp32), hence its wording and the option-syntax hint.
    True: _Job(("int8", "fp32"), "int8", "_is_vnni_supported",
               "DRL planner precision must be 'auto', 'int8' or 'fp32', not {precision!r} "
               "(e.g. drl:precision=fp32)"),
}


def resolve_precision(precision: str, *, inference: bool) -> Resolved:
    """``precision`` with ``"auto"`` resolved for the job (see the table in the module docstring).

    ``inference=False``: a network's modules (training, the learner, SAC): "fp32" / "bf16".
    ``inference=True``: the planner's packed path without autograd: "fp32" / "int8".
    Raises ValueError for a choice the job does not have.
    """
    job = _JOBS[bool(inference)]
    if precision == "auto":
        return job.fast if _cpu_has(job.cpu_probe) else "fp32"
    if precision not in job.explicit:
        raise ValueError(job.error.format(precision=precision))
    return cast(Resolved, precision)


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
    resolved = cast(Literal["fp32", "bf16"], resolve_precision(precision, inference=False))
    dtype = torch.bfloat16 if resolved == "bf16" else None
    for m in module.modules():
        if isinstance(m, MixedLinear):
            m.compute_dtype = dtype
    return resolved

