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
from deepexplore.sensing.reach import edge_cells, grid_path, grid_reach, nearest_target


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
    target = nearest_target(dist, cells)
    return anchor_path(graph, belief, frontiers, grid_path(parent, belief.shape, target), current, spacing)


def anchor_path(graph: InformativeGraph, belief: np.ndarray, frontiers: FrontierMap, path: np.ndarray,
                current: int, spacing: float) -> int | None:
    """Add anchors along the grid ``path`` (L, 2) from the robot to its last cell; return the
    node at that cell once the graph can route there from ``current``, else None. String-pulled
    anchors first, one per path cell when those do not join it."""
    target = (int(path[-1, 0]), int(path[-1, 1]))
    for chain in (string_pull(belief, path, max(1.0, spacing / 2.0)), path[1:]):
        graph.add_anchors_all(belief, frontiers, chain)
        node = graph.node_at(*target)
        if node == current:
            return node
        if node >= 0 and np.isfinite(graph.shortest_paths(current)[0][node]):
            return node
    return None

#: Chains :func:`connect_reachable` adds in one call at most: each joins a whole lattice
#: component (a room seen through its door), so a scan rarely needs more than one or two.
MAX_CHAINS = 8


def connect_reachable(graph: InformativeGraph, belief: np.ndarray, frontiers: FrontierMap,
                      robot_cell: tuple[int, int], current: int, spacing: float,
                      max_chains: int = MAX_CHAINS) -> int:
    """Join to the robot's part of the graph every node that the robot can reach on the grid
    but not on the graph; return how many anchors were added.

    The lattice misses doors and passages off its lines: the room behind such a door is known,
    its lattice nodes link to each other, but no straight k-NN edge crosses the wall to them,
    so every planner sees the room as out of reach and only the rescue (or the engine's grid
    fallback) ever gets the robot there. Here each such node, nearest to the robot on the grid
    first, gets a chain of anchors along the shortest grid path from the nearest node the
    graph does reach: string-pulled (:func:`string_pull`, at most half a lattice spacing
    apart), or one per cell when that still does not join them. A chain joins the node's whole
    lattice component, so later nodes of the same room need none. The chain runs through the
    gap itself: the door becomes graph nodes that the planners choose and the policy sees.
    """
    x0, y0 = int(robot_cell[0]), int(robot_cell[1])
    dist, _ = grid_reach(belief, x0, y0)
    added = 0
    for _ in range(max_chains):
        c = graph.coords[: graph.n]
        on_grid = dist[c[:, 1], c[:, 0]] >= 0
        joined = np.isfinite(graph.path_lengths(current))
        loose = np.nonzero(on_grid & ~joined)[0]
        if len(loose) == 0:
            break
        v = int(loose[np.argmin(dist[c[loose, 1], c[loose, 0]])])
        from_v, parent = grid_reach(belief, int(c[v, 0]), int(c[v, 1]))
        inside = np.nonzero(joined)[0]
        steps = from_v[c[inside, 1], c[inside, 0]].astype(np.float64)
        steps[steps < 0] = np.inf
        if not np.isfinite(steps).any():
            break
        u = int(inside[np.argmin(steps)])
        path = grid_path(parent, belief.shape, (int(c[u, 0]), int(c[u, 1])))[::-1]  # u ... v
        before = graph.n
        joined_v = anchor_path(graph, belief, frontiers, path, current, spacing)
        added += graph.n - before
        if joined_v is None:
            break  # the graph cannot route there even cell by cell (directed edges): left to the rescue
    return added
