"""What several benchmark scripts share: the graph-size bins of the decision tables and the CPU line.

Imported by bare name (``from common import BINS``), as the scripts run from this folder.
"""

from __future__ import annotations

import os
import platform

import torch

# Graph sizes (nodes) of the decision-cost tables: (lo, hi, label), both ends included.
BINS = [(0, 50, "<=50"), (51, 130, "51-130"), (131, 200, "131-200"), (201, 260, "201-260"), (261, 10**9, ">260")]


def cpu_line() -> str:
    """The CPU as the benchmarks print it: model, cores, the ISA torch dispatches to, VNNI / AMX."""
    model = platform.processor() or "cpu"
    try:
        with open("/proc/cpuinfo") as f:
            model = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    has = lambda probe: bool(getattr(torch.cpu, probe, lambda: False)())  # noqa: E731
    return (f"{model}, {os.cpu_count()} cores, torch {torch.__version__} ({torch.backends.cpu.get_cpu_capability()}), "
            f"VNNI {has('_is_vnni_supported')}, AMX {has('_is_amx_tile_supported')}, "
            f"load {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
