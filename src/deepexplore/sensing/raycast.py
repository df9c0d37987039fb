"""The one Bresenham line walk of deepexplore, used for line of sight and edge collision checks.

A segment is clear when every cell from its start up to (not including) its end cell is known
free. The end cell is excluded because frontier points and graph nodes are themselves known
free, and because that is the check the paper's code applies to edges and to node utility.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from deepexplore.sensing.belief import FREE


@nb.njit(cache=True, nogil=True, inline="always")
def _round(v: float) -> int:
    return int(np.round(v))


@nb.njit(cache=True, nogil=True)
def segment_clear(belief: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> bool:
    """True iff the Bresenham line from (x0, y0) to (x1, y1) crosses only known free cells."""
    xa = _round(x0)
    ya = _round(y0)
    xb = _round(x1)
    yb = _round(y1)
    h, w = belief.shape
    dx = abs(xb - xa)
    dy = abs(yb - ya)
    x = xa
    y = ya
    error = dx - dy
    x_inc = 1 if xb > xa else -1
    y_inc = 1 if yb > ya else -1
    dx *= 2
    dy *= 2
    while 0 <= x < w and 0 <= y < h:
        if x == xb and y == yb:
            return True
        if belief[y, x] != FREE:
            return False
        if error > 0:
            x += x_inc
            error -= dy
        else:
            y += y_inc
            error += dx
    # Left the map before reaching the end: the end lies outside, which is never clear.
    return False


@nb.njit(cache=True, nogil=True)
def segments_clear(belief: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Vectorised ``segment_clear`` over (M, 2) arrays of (x, y) start and end points."""
    m = starts.shape[0]
    out = np.empty(m, dtype=np.bool_)
    for i in range(m):
        out[i] = segment_clear(belief, starts[i, 0], starts[i, 1], ends[i, 0], ends[i, 1])
    return out
