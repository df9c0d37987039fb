"""A 360-degree 2-D lidar that writes what it sees into the belief map."""

from __future__ import annotations

import numba as nb
import numpy as np

from deepexplore.sensing.belief import FREE, OCCUPIED, UNKNOWN
from deepexplore.sensing.raycast import line_start, line_step


@nb.njit(cache=True, nogil=True)
def _cast_ray(
    belief: np.ndarray,
    free: np.ndarray,
    reachable: np.ndarray,
    xa: int,
    ya: int,
    xb: int,
    yb: int,
    max_wall_cells: int,
) -> int:
    """Walk one ray; return the number of reachable cells that turned from unknown to free."""
    h, w = free.shape
    error, x_inc, y_inc, dx2, dy2 = line_start(xa, ya, xb, yb)
    x = xa
    y = ya
    wall_cells = 0
    newly_free = 0
    while 0 <= x < w and 0 <= y < h:
        is_free = free[y, x]
        if not is_free:
            wall_cells += 1
            if wall_cells >= max_wall_cells:
                break
        elif wall_cells > 0:
            # The ray has crossed a wall and come out on the other side: stop, so that
            # nothing behind a wall is ever seen.
            break
        if x == xb and y == yb:
            break
        if belief[y, x] == UNKNOWN:
            if is_free:
                belief[y, x] = FREE
                if reachable[y, x]:
                    newly_free += 1
            else:
                belief[y, x] = OCCUPIED
        x, y, error = line_step(x, y, error, x_inc, y_inc, dx2, dy2)
    return newly_free


@nb.njit(cache=True, nogil=True)
def _scan(belief, free, reachable, x0, y0, sensor_range, num_rays, max_wall_cells):
    xa = int(np.round(x0))
    ya = int(np.round(y0))
    newly_free = 0
    for i in range(num_rays):
        angle = 2.0 * np.pi * i / num_rays
        xb = int(np.round(x0 + np.cos(angle) * sensor_range))
        yb = int(np.round(y0 + np.sin(angle) * sensor_range))
        newly_free += _cast_ray(belief, free, reachable, xa, ya, xb, yb, max_wall_cells)
    return newly_free


def scan(
    belief: np.ndarray,
    free: np.ndarray,
    reachable: np.ndarray,
    position: tuple[float, float],
    sensor_range: float,
    num_rays: int = 720,
    max_wall_cells: int = 10,
) -> int:
    """Cast ``num_rays`` evenly spaced rays from ``position`` into ``belief`` (in place).

    Rays mark the free cells they cross and up to ``max_wall_cells`` consecutive wall cells,
    then stop. The cell at the exact end of a ray is not marked (the paper's sensor). Returns
    how many cells of ``reachable`` became known free, so that the explored count can be kept
    without rescanning the map.
    """
    return int(
        _scan(belief, free, reachable, float(position[0]), float(position[1]),
              float(sensor_range), int(num_rays), int(max_wall_cells))
    )


def scan_bounds(position: tuple[float, float], sensor_range: float, shape: tuple[int, int]):
    """The (x0, x1, y0, y1) inclusive cell box a scan from ``position`` can change."""
    r = int(np.ceil(sensor_range)) + 1
    x, y = int(round(position[0])), int(round(position[1]))
    h, w = shape
    return max(0, x - r), min(w - 1, x + r), max(0, y - r), min(h - 1, y + r)
