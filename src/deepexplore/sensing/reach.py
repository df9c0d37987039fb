"""Reachability on a grid: which free cells a robot reaches from a start cell.

The one home of the idea. A planning cell is free only if a robot centred there clears every
obstacle (the caller inflates obstacles by the robot's radius first), so 4-connected free cells
are the places a disc robot can reach; a diagonal step between two corner-touching obstacle
cells is a gap of zero width. Two shapes of the same answer:

- :func:`grid_reach` (a compiled BFS on a belief: steps and parents, for paths), with
  :func:`grid_path`, :func:`nearest_target` and :func:`edge_cells`: the engine decides ``done``
  with it, and the simulator finds the frontier that its graph misses with it
  (:mod:`deepexplore.graph.anchors`).
- :func:`disc_reachable` (a mask on a ground truth: the area a disc covers from a start, or a
  point robot's connected free cells) and :func:`free_components` (the labels it is built on):
  what an episode must map (``sim.explorer.robot_reachable``, ``online.simrobot.SimRobot``).
"""

from __future__ import annotations

import numba as nb
import numpy as np
from scipy import ndimage

from deepexplore.sensing.belief import FREE, UNKNOWN

#: Neighbourhoods of :func:`free_components`: 4 (edges) is a disc robot's, 8 (edges and corners)
#: the pixel profile's point robot, which the paper's Dungeon maps count diagonal steps for.
_STRUCTURES = {4: ndimage.generate_binary_structure(2, 1), 8: np.ones((3, 3), dtype=bool)}


def free_components(free: np.ndarray, connectivity: int = 4) -> np.ndarray:
    """``scipy.ndimage.label`` of ``free`` with ``connectivity`` 4 or 8 (0 on blocked cells)."""
    if connectivity not in _STRUCTURES:
        raise ValueError(f"connectivity must be 4 or 8, got {connectivity!r}")
    return ndimage.label(free, structure=_STRUCTURES[connectivity])[0]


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


def disc_reachable(free: np.ndarray, start: tuple[int, int], kernel: np.ndarray | None,
                   connectivity: int = 4) -> np.ndarray:
    """The free cells a robot starting at ``start`` ((x, y)) can cover: the centres it can
    reach (free cells whose disc, ``kernel`` of :func:`deepexplore.sensing.occupancy.inflation_kernel`,
    is all free, ``connectivity``-connected to the start) swept by the disc. ``kernel`` None: a
    robot no wider than a cell, the connected free cells themselves. A start that is no centre
    moves to the nearest centre first.

    ``connectivity`` is 4 for a disc robot (a diagonal step between corner-touching walls is a
    gap of zero width) and 8 only for the pixel profile's point robot (``kernel`` None), whose
    reachable set the paper's Dungeon episodes count diagonally connected."""
    centres = free if kernel is None else ndimage.binary_erosion(free, structure=kernel, border_value=0)
    x, y = start
    if not centres[y, x]:
        ys, xs = np.nonzero(centres)
        if len(ys) == 0:
            raise ValueError(f"no free cell clears a disc of this radius on the {free.shape[1]} x {free.shape[0]} map")
        i = int(np.argmin((xs - x) ** 2 + (ys - y) ** 2))
        x, y = int(xs[i]), int(ys[i])
    labels = free_components(centres, connectivity)
    reach = labels == labels[y, x]
    return reach if kernel is None else ndimage.binary_dilation(reach, structure=kernel) & free
