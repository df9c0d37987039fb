"""Where a disc robot can drive on a belief: 4-connected known free cells.

A planning cell is free only if a robot centred there clears every obstacle (the caller
inflates obstacles by the robot's radius first), so 4-connected free cells are the places a
disc robot can reach; a diagonal step between two corner-touching obstacle cells is a gap of
zero width. The engine decides ``done`` with it, and the simulator finds the frontier that its
graph misses with it (:mod:`deepexplore.graph.anchors`).
"""

from __future__ import annotations

import numba as nb
import numpy as np
from scipy import ndimage

from deepexplore.sensing.belief import FREE, UNKNOWN


@nb.njit(cache=True, nogil=True)
def grid_reach(belief, x0, y0):
    """(steps, parents) of a breadth-first search over 4-connected ``FREE`` cells from (x0, y0):
    steps (int32, -1 where unreachable) and each cell's parent as a flat index (-1 at the
    source and where unreached). All -1 when the source itself is not free."""
    h, w = belief.shape
    dist = np.full((h, w), -1, dtype=np.int32)
    parent = np.full(h * w, -1, dtype=np.int64)
    if belief[y0, x0] != FREE:
        return dist, parent
    queue = np.empty(h * w, dtype=np.int64)
    dist[y0, x0] = 0
    queue[0] = y0 * w + x0
    head, tail = 0, 1
    while head < tail:
        v = queue[head]
        head += 1
        y = v // w
        x = v - y * w
        d = dist[y, x] + 1
        for k in range(4):
            nx = x + (1 if k == 0 else -1 if k == 1 else 0)
            ny = y + (1 if k == 2 else -1 if k == 3 else 0)
            if 0 <= nx < w and 0 <= ny < h and dist[ny, nx] < 0 and belief[ny, nx] == FREE:
                dist[ny, nx] = d
                parent[ny * w + nx] = v
                queue[tail] = ny * w + nx
                tail += 1
    return dist, parent


def grid_path(parent: np.ndarray, shape: tuple[int, int], target: tuple[int, int]) -> np.ndarray:
    """(L, 2) cells (x, y) from the search's source to ``target`` along ``grid_reach``'s parents."""
    w = shape[1]
    flat = [int(target[1]) * w + int(target[0])]
    while parent[flat[-1]] >= 0:
        flat.append(int(parent[flat[-1]]))
    flat = np.asarray(flat[::-1], dtype=np.int64)
    return np.stack([flat % w, flat // w], axis=1)


def nearest_target(dist: np.ndarray, cells: np.ndarray) -> tuple[int, int]:
    """The cell (x, y) of ``cells`` ((M, 2), reached by the search) fewest steps from its
    source, the source's own cell last: a frontier there is one its scans did not clear."""
    steps = dist[cells[:, 1], cells[:, 0]].astype(np.float64)
    if (steps > 0).any():
        steps[steps == 0] = np.inf
    i = int(np.argmin(steps))
    return int(cells[i, 0]), int(cells[i, 1])


def edge_cells(belief: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(M, 2) cells (x, y), row-major, that the search reached and that touch an unknown cell
    (4-neighbours): where a robot's scan can still reveal something."""
    unknown = belief == UNKNOWN
    touch = np.zeros_like(unknown)
    touch[1:, :] |= unknown[:-1, :]
    touch[:-1, :] |= unknown[1:, :]
    touch[:, 1:] |= unknown[:, :-1]
    touch[:, :-1] |= unknown[:, 1:]
    ys, xs = np.nonzero(touch & (dist >= 0))
    return np.stack([xs, ys], axis=1).astype(np.int64)


def disc_reachable(free: np.ndarray, start: tuple[int, int], kernel: np.ndarray | None) -> np.ndarray:
    """The free cells a disc robot starting at ``start`` ((x, y)) can cover: the centres it
    can reach (free cells whose disc, ``kernel`` of :func:`deepexplore.sensing.occupancy.inflation_kernel`, is all free,
    4-connected to the start) swept by the disc. ``kernel`` None: a robot no wider than a
    cell, the 4-connected free cells themselves."""
    centres = free if kernel is None else ndimage.binary_erosion(free, structure=kernel, border_value=0)
    x, y = start
    if not centres[y, x]:
        ys, xs = np.nonzero(centres)
        if len(ys) == 0:
            raise ValueError(f"no free cell clears a disc of this radius on the {free.shape[1]} x {free.shape[0]} map")
        i = int(np.argmin((xs - x) ** 2 + (ys - y) ** 2))
        x, y = int(xs[i]), int(ys[i])
    labels, _ = ndimage.label(centres, structure=ndimage.generate_binary_structure(2, 1))
    reach = labels == labels[y, x]
    return reach if kernel is None else ndimage.binary_dilation(reach, structure=kernel) & free
