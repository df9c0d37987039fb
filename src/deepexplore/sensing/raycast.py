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


@nb.njit(cache=True, nogil=True, inline="always")
def line_start(xa: int, ya: int, xb: int, yb: int) -> tuple[int, int, int, int, int]:
    """(error, x_inc, y_inc, 2*dx, 2*dy): the state of a Bresenham walk from (xa, ya) to (xb, yb)."""
    dx = abs(xb - xa)
    dy = abs(yb - ya)
    return dx - dy, 1 if xb > xa else -1, 1 if yb > ya else -1, 2 * dx, 2 * dy


@nb.njit(cache=True, nogil=True, inline="always")
def line_step(x: int, y: int, error: int, x_inc: int, y_inc: int, dx2: int, dy2: int) -> tuple[int, int, int]:
    """One cell further along the walk: (x, y, error)."""
    if error > 0:
        return x + x_inc, y, error - dy2
    return x, y + y_inc, error + dx2


@nb.njit(cache=True, nogil=True)
def segment_clear(belief: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> bool:
    """True iff the Bresenham line from (x0, y0) to (x1, y1) crosses only known free cells."""
    xa = _round(x0)
    ya = _round(y0)
    xb = _round(x1)
    yb = _round(y1)
    h, w = belief.shape
    error, x_inc, y_inc, dx2, dy2 = line_start(xa, ya, xb, yb)
    x = xa
    y = ya
    while 0 <= x < w and 0 <= y < h:
        if x == xb and y == yb:
            return True
        if belief[y, x] != FREE:
            return False
        x, y, error = line_step(x, y, error, x_inc, y_inc, dx2, dy2)
    # Left the map before reaching the end: the end lies outside, which is never clear.
    return False


@nb.njit(cache=True, nogil=True)
def line_cells(xa: int, ya: int, xb: int, yb: int) -> np.ndarray:
    """(n, 2) cells (x, y) of the walk from (xa, ya) to (xb, yb), both ends included."""
    error, x_inc, y_inc, dx2, dy2 = line_start(xa, ya, xb, yb)
    # Each step moves along x or y, never both: |dx| + |dy| steps.
    out = np.empty((abs(xb - xa) + abs(yb - ya) + 1, 2), dtype=np.int64)
    x, y, n = xa, ya, 0
    out[0, 0], out[0, 1] = x, y
    while not (x == xb and y == yb):
        x, y, error = line_step(x, y, error, x_inc, y_inc, dx2, dy2)
        n += 1
        out[n, 0], out[n, 1] = x, y
    return out[: n + 1]


@nb.njit(cache=True, nogil=True)
def segments_clear(belief: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Vectorised ``segment_clear`` over (M, 2) arrays of (x, y) start and end points."""
    m = starts.shape[0]
    out = np.empty(m, dtype=np.bool_)
    for i in range(m):
        out[i] = segment_clear(belief, starts[i, 0], starts[i, 1], ends[i, 0], ends[i, 1])
    return out
