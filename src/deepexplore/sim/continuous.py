"""Continuous-motion exploration (issue 4, item 4): drive, scan along the way, replan on a clock.

The discrete :class:`~deepexplore.sim.explorer.Explorer` teleports the robot from node to node
and decides on arrival. :class:`ContinuousExplorer` keeps the same belief, frontiers and
informative graph but gives the robot a float position that moves at ``config.speed_cells``
cells per second along straight graph edges, and :func:`deepexplore.sim.episode.run_continuous_episode`
asks the planner again every ``config.replan_period_s`` seconds of simulated time, wherever
the robot is.

Design choices (all documented here, once):

- **Where the robot is.** The robot is always on a graph edge ``(a, b)`` at progress ``s``
  cells from ``a`` (or exactly at a node). Graph nodes are never removed and known cells never
  change, so an edge that was clear stays clear: the robot is always connected to the graph
  and no node for the robot's position has to be added to it. ``sim.current`` -- what planners
  see -- is the node the robot is at or *last passed* (``a`` while it drives from ``a`` to
  ``b``); nodes passed are marked visited (the guidepost) on arrival, as in the discrete sim.
- **Routing.** A waypoint (any node, not necessarily a neighbour) is reached along the
  shortest path of the dense informative graph from the robot's *position*: Dijkstra runs
  from a virtual source joined to ``a`` (cost ``s``) and ``b`` (cost ``L - s``), so a
  mid-edge change of waypoint either continues to ``b`` or turns back to ``a``, whichever
  is shorter. Turning back retraces the same edge.
  Edges can also leave the graph (a node's k nearest change when a closer node appears);
  when the next edge of the route is gone, the path to the same waypoint is planned again
  (counted in ``reroutes``). When nothing is reachable on the directed graph but frontiers
  are reachable with edges driven backwards (a one-way region), the robot drives out that
  way (``escape_route``, counted in ``escapes``).
- **Collision semantics.** The repository's one rule for "a straight segment is free" is
  :func:`~deepexplore.sensing.raycast.segment_clear` (the Bresenham cells of the segment).
  Before the robot drives (any part of) an edge, the edge is checked with ``segment_clear``
  on the belief *at that moment*; a failed check raises :class:`UnsafeMotionError` (it cannot
  happen for graph edges, whose cells are known free forever). Partial motions lie on the
  checked edge, and the cells the robot occupies are that edge's Bresenham cells. Every
  motion is logged in ``motion_log`` with the number of scans done when it was checked, and
  ``known_at`` stamps every cell with the scan that revealed it, so tests can rebuild the
  belief at any moment and replay the checks (see :meth:`ContinuousExplorer.belief_at`).
- **Sensing.** The lidar scans from every cell the robot enters (each Bresenham cell of the
  edge, i.e. at least once per cell along the edge's major axis -- at most sqrt(2) cells of
  motion on a diagonal), which includes the cell of the node it arrives at; frontiers and
  graph are updated incrementally after each scan (the discrete sim's ``_sense``).
- **Time.** Driving takes distance / speed; the sensing updates' wall time is kept in
  ``sense_s`` until the episode loop charges it, with the next decision, to the simulated
  clock (the paper's per-step planning time: frontiers + graph update + inference). The
  loop, its clock and its oscillation guard live in :mod:`deepexplore.sim.episode`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from deepexplore.sensing.belief import UNKNOWN
from deepexplore.sensing.frontiers import FrontierMap
from deepexplore.sensing.lidar import scan, scan_bounds
from deepexplore.sensing.raycast import line_cells, segment_clear
from deepexplore.sim.explorer import Explorer

__all__ = ["ContinuousExplorer", "Motion", "UnsafeMotionError", "bresenham_cells"]

NEVER = np.iinfo(np.int32).max


class UnsafeMotionError(RuntimeError):
    """A motion whose segment is not known free (a bug: graph edges are always clear)."""


def bresenham_cells(a: tuple[int, int], b: tuple[int, int]) -> list[tuple[int, int]]:
    """The cells of the Bresenham line from ``a`` to ``b``, both ends included.

    The walk of :func:`~deepexplore.sensing.raycast.segment_clear` (``line_cells``), so the cells
    a robot occupies on an edge are exactly the cells that check found free.
    """
    return [(int(x), int(y)) for x, y in line_cells(int(a[0]), int(a[1]), int(b[0]), int(b[1]))]


class Motion(NamedTuple):
    """One logged motion: the robot set off from ``(x, y)`` along edge ``(ax, ay)-(bx, by)``
    (towards b if ``forward``) after ``scans`` scans; its points start at
    ``trajectory[traj_index]`` and run to the next motion's first point (or the end)."""

    x: float
    y: float
    ax: float
    ay: float
    bx: int
    by: int
    scans: int
    forward: int
    traj_index: int


@dataclass
class _Edge:
    a: int
    b: int
    pa: np.ndarray  # float (x, y) of a
    pb: np.ndarray
    length: float
    cells: list[tuple[int, int]]

    def point(self, s: float) -> tuple[float, float]:
        t = 0.0 if self.length == 0 else s / self.length
        p = self.pa + t * (self.pb - self.pa)
        return float(p[0]), float(p[1])

    def boundary(self, i: int, forward: bool) -> float:
        """Progress at which the robot leaves cell ``i`` (towards b if ``forward``)."""
        m = len(self.cells) - 1
        return ((i + 0.5) if forward else (i - 0.5)) / m * self.length


class ContinuousExplorer(Explorer):
    """An :class:`Explorer` whose robot drives continuously; see the module docstring.

    State beyond the discrete sim: ``pose`` (float x, y in cells), ``edge``/``progress``
    (the edge the robot is on and how far along it), ``route`` (nodes still to pass),
    ``clock`` (simulated seconds), ``trajectory`` (float points, one per scan and per turn),
    ``motion_log`` and ``known_at`` (for replaying the collision checks).
    """

    far_waypoints = True
    #: compute node utilities once per drive rather than after every scan (same values)
    defer_utility = True

    # ------------------------------------------------------------------ episode
    def reset(self) -> None:
        self.known_at = np.full(self.map.shape, NEVER, dtype=np.int32)
        self.scans = 0
        self.sense_s = 0.0  # wall time of sensing updates not yet charged to a decision
        self.clock = 0.0
        self.drive_time = 0.0
        self.idle_time = 0.0
        self.think_time = 0.0
        self.edge: _Edge | None = None
        self.progress = 0.0
        self.cell_i = 0
        self.forward = True
        self.route: list[int] = []
        self.route_reversible = False
        self.reroutes = 0  # routes planned again because one of their edges left the graph
        self.waypoint: int | None = None
        self.motion_log: list[Motion] = []
        super().reset()
        self.join_gaps()
        self.pose = (float(self.position[0]), float(self.position[1]))
        self.trajectory = [self.pose]
        self.sense_s = 0.0

    def _sense(self) -> int:
        """Scan from the robot's cell ``self.position``; update frontiers and graph (not current)."""
        t0 = time.perf_counter()
        cfg = self.config
        box = scan_bounds(self.position, cfg.sensor_range, self.map.shape)
        x0, x1, y0, y1 = box
        before = self.belief[y0:y1 + 1, x0:x1 + 1] == UNKNOWN
        self.known_reachable += scan(self.belief, self.map.free, self.reachable, self.position,
                                     cfg.sensor_range, cfg.num_rays, cfg.max_wall_cells)
        self.scans += 1
        seen = before & (self.belief[y0:y1 + 1, x0:x1 + 1] != UNKNOWN)
        self.known_at[y0:y1 + 1, x0:x1 + 1][seen] = self.scans
        if self.frontiers is None:
            self.frontiers = FrontierMap(self.belief, cfg.frontier_block)
            observed = 0
        else:
            # Frontiers and graph change only where cells did: most scans along a path reveal
            # a thin crescent ahead, or nothing at all, so update for their bounding box only.
            rows, cols = np.nonzero(seen.any(axis=1))[0], np.nonzero(seen.any(axis=0))[0]
            if len(rows) == 0:
                self.sense_s += time.perf_counter() - t0
                return 0
            box = (x0 + int(cols[0]), x0 + int(cols[-1]), y0 + int(rows[0]), y0 + int(rows[-1]))
            x0, x1, y0, y1 = box
            b = self.frontiers.block
            bx0, bx1 = max(0, x0 // b - 1), x1 // b + 2
            by0, by1 = max(0, y0 // b - 1), y1 // b + 2
            fb = self.frontiers.frontier[by0:by1, bx0:bx1].copy()
            self.frontiers.update(self.belief, box)
            observed = int((fb & ~self.frontiers.frontier[by0:by1, bx0:bx1]).sum())
        # Utilities wait until the drive ends (``drive`` flushes them): one computation for all
        # the scans of a replanning step (see ``InformativeGraph``).
        self.graph.update_all(self.belief, self.frontiers, box, defer=self.defer_utility)
        self.sense_s += time.perf_counter() - t0
        return observed

    def move_to(self, node: int):  # pragma: no cover - guard against mixing the two sims
        raise NotImplementedError("ContinuousExplorer drives with drive(); use sim.episode.run_continuous_episode")

    def belief_at(self, scans: int) -> np.ndarray:
        """The belief as it was after the first ``scans`` scans (cells never change once known)."""
        out = self.belief.copy()
        out[self.known_at > scans] = UNKNOWN
        return out

    # ------------------------------------------------------------------ geometry
    def _node_xy(self, i: int) -> np.ndarray:
        return self.graph.coords[i].astype(float)

    def _make_edge(self, a: int, b: int) -> _Edge:
        pa, pb = self._node_xy(a), self._node_xy(b)
        if not segment_clear(self.belief, pa[0], pa[1], pb[0], pb[1]):
            raise UnsafeMotionError(f"edge {a}->{b} {tuple(pa)}->{tuple(pb)} is not known free")
        cells = bresenham_cells(tuple(self.graph.coords[a]), tuple(self.graph.coords[b]))
        return _Edge(a, b, pa, pb, float(np.hypot(*(pb - pa))), cells)

    @property
    def at_node(self) -> bool:
        return self.edge is None

    def route_from_pose(self, target: int) -> list[int] | None:
        """Nodes to pass, in order, to reach ``target`` from the robot's position (None: unreachable).

        When the robot is mid-edge the first node is one end of that edge (turning back to
        ``a`` or going on to ``b``); at a node the list starts after it.
        """
        g = self.graph
        n = g.n
        if self.edge is None:
            if target == self.current:
                return []
            dist, pred = g.shortest_paths(self.current)
            if not np.isfinite(dist[target]):
                return None
            src = self.current
        else:
            e = self.edge
            adj = g.adjacency().tocoo()
            rows = np.concatenate([adj.row, [n, n]])
            cols = np.concatenate([adj.col, [e.a, e.b]])
            w = np.concatenate([adj.data, [max(self.progress, 1e-9), max(e.length - self.progress, 1e-9)]])
            m = csr_matrix((w, (rows, cols)), shape=(n + 1, n + 1))
            dist, pred = dijkstra(m, directed=True, indices=n, return_predecessors=True)
            if not np.isfinite(dist[target]):
                return None
            src = n
        path = [int(target)]
        while pred[path[-1]] != src:
            path.append(int(pred[path[-1]]))
        return path[::-1]

    # ------------------------------------------------------------------ motion
    def _arrive(self, node: int) -> None:
        self.edge = None
        self.progress = 0.0
        self.cell_i = 0
        self.current = int(node)
        xy = self.graph.coords[node]
        self.position = (int(xy[0]), int(xy[1]))
        self.pose = (float(xy[0]), float(xy[1]))
        self.graph.mark_visited(node)

    def _start_next_edge(self) -> bool:
        """Put the robot on the edge towards ``route[0]``; False if the route is done."""
        if self.edge is not None:
            return True
        while self.route and self.route[0] == self.current:
            self.route.pop(0)
        if not self.route:
            return False
        nxt = self.route[0]
        g = self.graph
        backwards = self.route_reversible and not g.is_neighbour(self.current, nxt) \
            and g.is_neighbour(nxt, self.current)
        if not g.is_neighbour(self.current, nxt) and not backwards:
            # k-NN rows change as nodes appear (a diagonal edge gives way to a newly found
            # lattice neighbour), so a route planned a few scans ago may use an edge that has
            # left the graph: plan the path to the same waypoint again on today's graph.
            route = self.route_from_pose(self.route[-1])
            if not route or not g.is_neighbour(self.current, route[0]):
                raise UnsafeMotionError(f"route step {self.current}->{nxt} is not a graph edge and "
                                        f"node {self.route[-1]} cannot be reached any more")
            self.reroutes += 1
            self.route = route
            nxt = route[0]
        if not backwards:
            self.edge = self._make_edge(self.current, nxt)
            self.progress = 0.0
            self.cell_i = 0
            self.forward = True
        else:
            # Only the edge nxt -> current exists (see escape_route): drive it backwards, over
            # its own cells, as a mid-edge turnaround does.
            self.edge = self._make_edge(nxt, self.current)
            self.progress = self.edge.length
            self.cell_i = len(self.edge.cells) - 1
            self.forward = False
        self._log_motion()
        return True

    def escape_route(self) -> list[int] | None:
        """From a node: a route to the nearest frontier candidate over edges taken in either
        direction, or None if there is none.

        The dense graph is directed (k-NN rows: A may list B among its k nearest while B does
        not list A), so a region can be entered along edges with no way back, and planners,
        which route on the directed graph, then see nothing reachable and would end the episode
        early. Driving an edge backwards retraces the forward edge's own
        cells, known free, so the symmetrised graph is safe to drive on.
        """
        g = self.graph
        adj = g.adjacency()
        dist, pred = dijkstra(adj.maximum(adj.T), directed=True, indices=self.current, return_predecessors=True)
        cand = self.frontier_candidates(np.isfinite(dist[: g.n]))
        if len(cand) == 0:
            return None
        path = [int(cand[np.argmin(dist[cand])])]
        while pred[path[-1]] != self.current:
            path.append(int(pred[path[-1]]))
        return path[::-1]

    def _log_motion(self) -> None:
        e = self.edge
        ax, ay = self.graph.coords[e.a]
        bx, by = self.graph.coords[e.b]
        self.motion_log.append(Motion(self.pose[0], self.pose[1], float(ax), float(ay), int(bx), int(by),
                                      self.scans, int(self.forward), len(self.trajectory) - 1))

    def set_route(self, route: list[int], reversible: bool = False) -> None:
        """Follow ``route`` (from :meth:`route_from_pose`); may turn the robot around mid-edge.

        ``reversible``: the route may drive edges backwards (an :meth:`escape_route`).
        """
        self.route = list(route)
        self.route_reversible = reversible
        e = self.edge
        if e is None or not self.route:
            return
        want_b = self.route[0] == e.b
        if self.route[0] not in (e.a, e.b):
            raise UnsafeMotionError("a mid-edge route must start at an end of the edge")
        if want_b != self.forward:
            # Turn around on the same edge: re-check it on today's belief and log the motion.
            if not segment_clear(self.belief, e.pa[0], e.pa[1], e.pb[0], e.pb[1]):
                raise UnsafeMotionError(f"edge {e.a}->{e.b} is not known free")
            self.forward = want_b
            self._log_motion()

    def drive(self, max_cells: float) -> tuple[float, bool]:
        """Drive at most ``max_cells`` along the route, scanning in each new cell.

        Returns (cells driven, whether the route's last node was reached). Stops early when the
        exploration is done.
        """
        driven = 0.0
        while driven < max_cells - 1e-12:
            if not self._start_next_edge():
                break
            e = self.edge
            i = self.cell_i
            m = len(e.cells) - 1
            end = e.length if self.forward else 0.0
            at_last = (i == m) if self.forward else (i == 0)
            stop = end if at_last else e.boundary(i, self.forward)
            step = abs(stop - self.progress)
            left = max_cells - driven
            if step > left:
                self.progress += left if self.forward else -left
                driven += left
                self.pose = e.point(self.progress)
                self.trajectory.append(self.pose)
                break
            driven += step
            self.progress = stop
            self.pose = e.point(self.progress)
            if at_last:
                node = e.b if self.forward else e.a
                self._arrive(node)
                if self.route and self.route[0] == node:
                    self.route.pop(0)
                self.trajectory.append(self.pose)
            else:
                # Crossed into the next cell: scan from it.
                j = i + 1 if self.forward else i - 1
                self.cell_i = j
                self.position = e.cells[j]
                self.trajectory.append(self.pose)
                self._sense()
                if self.done:
                    break
        self.travel_distance += driven
        t0 = time.perf_counter()
        self.graph.flush_utility()
        self.join_gaps()
        self.sense_s += time.perf_counter() - t0
        return driven, (self.edge is None and not self.route)
