"""What the metric-grid generators share: one free area around the start, starts on the node lattice.

The office (:mod:`deepexplore.maps.office`) and forest (:mod:`deepexplore.maps.forest`)
generators each return one 4-connected free area (hence one 8-connected area, which is what the
simulator's reachable set uses) containing the start: anything cut off is filled in, so every
free cell can be seen by a lidar that walks 4-connected rays.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

_CROSS = ndimage.generate_binary_structure(2, 1)


def keep_component(free: np.ndarray, start: tuple[int, int]) -> tuple[np.ndarray, int]:
    """Keep the 4-connected free component of ``start``; return it and the cells filled in."""
    labels, _ = ndimage.label(free, structure=_CROSS)
    keep = labels == labels[start[1], start[0]]
    return keep, int(free.sum() - keep.sum())


def stable_lattice(n: int, spacing: float) -> np.ndarray:
    """Cells 0..n-1 that are lattice coordinates whether s/2 + i*s is rounded half up or half
    to even (for s = 5: 8, 18, 28, ...)."""
    ok = np.zeros(n, dtype=bool)
    if spacing <= 0:
        return ok
    t = np.arange(spacing / 2, n, spacing)
    even, up = np.round(t).astype(np.int64), np.floor(t + 0.5).astype(np.int64)
    c = even[(even == up) & (even < n)]
    ok[c] = True
    return ok
