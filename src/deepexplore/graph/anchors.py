"""Anchor nodes: graph nodes where the lattice leaves a reachable frontier out of reach.

The informative graph's nodes are lattice points (paper §IV-B) joined by straight k-NN edges.
On real floors that misses places a robot can drive to: a 0.8 m door at 0.4 m cells is two
cells wide, and no straight edge between 2 m lattice points need pass through it; a pocket
behind a pillar is seen by no lattice node. A planner then finds nothing left on its graph
while frontiers remain (``no_target`` before done).

:func:`anchor_frontier` is the rescue. It searches the belief for the nearest frontier a disc
robot can drive to (:mod:`deepexplore.sensing.reach`: 4-connected known free cells, the
nearest free cell touching unknown space), and adds nodes along the grid path from the robot
to it: string-pulled (each anchor in line of sight of the previous one, at most half a
lattice spacing apart, so that consecutive anchors are among each other's k nearest nodes),
and, if the graph still cannot route there, one anchor per path cell (consecutive cells are
4-neighbours, so with k >= 5 they always share an edge). The anchors stay: the graph keeps
them like the start node (``LatticeGraph.add_anchors``), so ``update`` still equals
``rebuild`` for the same anchors.

Why a rescue and not more lattice: extra nodes change every planner's decision space and the
learned policy's inputs everywhere; the rescue adds nodes only where the graph has already
failed, so maps the lattice serves (the Dungeon maps) run as before.
"""

from __future__ import annotations

import math

import numpy as np

from deepexplore.graph.informative import InformativeGraph
from deepexplore.sensing.frontiers import FrontierMap
from deepexplore.sensing.raycast import segment_clear
from deepexplore.sensing.reach import edge_cells, grid_path, grid_reach


def string_pull(belief: np.ndarray, path: np.ndarray, max_len: float) -> np.ndarray:
    """Cells of ``path`` (L, 2) kept as waypoints: each in line of sight of the previous kept
    one and at most ``max_len`` cells from it; the last cell always kept, the first never."""
    kept: list[int] = []
    last = 0
    for i in range(1, len(path)):
        (x0, y0), (x1, y1) = path[last], path[i]
        if math.hypot(x1 - x0, y1 - y0) > max_len or not segment_clear(belief, int(x0), int(y0), int(x1), int(y1)):
            if i - 1 > last:
                kept.append(i - 1)
                last = i - 1
            else:  # adjacent cells: always in sight of each other
                kept.append(i)
                last = i
    if len(path) > 1 and (not kept or kept[-1] != len(path) - 1):
        kept.append(len(path) - 1)
    return path[np.asarray(kept, dtype=np.int64)] if kept else path[:0]


def anchor_frontier(graph: InformativeGraph, belief: np.ndarray, frontiers: FrontierMap,
                    robot_cell: tuple[int, int], current: int, spacing: float) -> int | None:
    """Add anchors to the nearest reachable frontier cell; return its node, or None when no
    free cell the robot can drive to touches unknown space (or the graph still cannot route
    to it). ``spacing`` is the lattice spacing in cells."""
    x0, y0 = int(robot_cell[0]), int(robot_cell[1])
    dist, parent = grid_reach(belief, x0, y0)
    cells = edge_cells(belief, dist)
    if len(cells) == 0:
        return None
    steps = dist[cells[:, 1], cells[:, 0]].astype(np.float64)
    if (steps > 0).any():
        steps[steps == 0] = np.inf  # the robot's own cell: its scans did not clear it
    target = tuple(int(v) for v in cells[int(np.argmin(steps))])
    path = grid_path(parent, belief.shape, target)
    for chain in (string_pull(belief, path, max(1.0, spacing / 2.0)), path[1:]):
        graph.add_anchors_all(belief, frontiers, chain)
        node = graph.node_at(*target)
        if node == current:
            return node
        if node >= 0 and np.isfinite(graph.shortest_paths(current)[0][node]):
            return node
    return None
