"""A hierarchical frontier planner in the spirit of TARE (Cao et al., RSS 2021).

Two levels, both re-solved at every decision (the robot moves one graph edge per decision):

- **Global**: the frontier candidates (``frontier_candidates``: utility > 0, else any node
  still seeing a frontier) *outside* the local horizon are grouped into grid cells of
  ``cluster_cell`` sensor ranges; one cell is one cluster, represented by its candidate
  nearest to the robot in graph distance. An open TSP from the robot over the
  representatives (graph distances by Dijkstra on the informative graph; exact Held-Karp up
  to ``exact_max`` clusters, else nearest neighbour + 2-opt, both deterministic) orders
  them; the first cluster of the tour is the global goal.
- **Local**: candidates within ``local_horizon`` sensor ranges of graph distance are the
  possible viewpoints. For each, the frontier points within utility range and in line of
  sight (the same Bresenham test as node utility) are its frontier set; a greedy set cover
  picks up to ``max_viewpoints`` of them, best ``new points / (graph distance + lam sensor
  ranges)`` first (``lam=None``: most new points first), ties to the nearer node, until no
  pick adds more than the utility threshold. The distance term is there because pure
  coverage sends the robot to far "best" viewpoints that the scans on the way make
  pointless, which lengthens the tours. The viewpoints are ordered by an exact open TSP
  from the robot that *ends at the global goal* (TARE's local path joins the global path),
  or is free-ended when no global cluster exists.

The first viewpoint of the local tour (else the global goal) becomes the target; the planner
returns the first node on the graph's shortest path to it. The target is kept (``commit``)
until it is reached, stops being a frontier candidate, or was not reached within twice its
hop count + 4 decisions; only then are both levels re-solved. Without the commitment the
robot dithers: one step towards the first viewpoint makes another one first, and back
(seen on the office maps, where the large profile's 4-neighbour lattice makes every step
count). Everything is deterministic.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from scipy.sparse.csgraph import dijkstra

from deepexplore.planners.base import PlannerView, first_step_towards
from deepexplore.planners.tsp import open_tour
from deepexplore.sensing.raycast import segment_clear


@nb.njit(cache=True, nogil=True)
def _visibility(belief, nodes_xy, pts, radius):
    """(N, M) bool: frontier point m strictly within ``radius`` and in line of sight of node n."""
    n = nodes_xy.shape[0]
    m = pts.shape[0]
    out = np.zeros((n, m), dtype=np.bool_)
    r2 = radius * radius
    for i in range(n):
        x = nodes_xy[i, 0]
        y = nodes_xy[i, 1]
        for j in range(m):
            dx = pts[j, 0] - x
            dy = pts[j, 1] - y
            if dx * dx + dy * dy >= r2:
                continue
            out[i, j] = segment_clear(belief, x, y, pts[j, 0], pts[j, 1])
    return out


class HierarchicalPlanner:
    """TARE-like planner: a local viewpoint-cover tour joined to a global TSP over clusters.

    Lengths are in sensor ranges of the simulator's profile, so the small and large profiles
    behave alike: ``local_horizon`` (graph distance of the local viewpoints), ``cluster_cell``
    (grid cell side of the global clusters). ``max_viewpoints`` caps the local cover,
    ``exact_max`` the size of the exactly solved global TSP, ``commit`` keeps a target until
    it is reached or worthless (see the module docstring), or, with ``keep_fraction`` > 0,
    until its gain falls below that fraction of its gain when chosen; ``lam`` (sensor ranges)
    is the distance offset of the cost-aware local cover. ``stats`` counts decisions,
    replans (both levels solved), targets from the local / global level and dropped targets;
    ``last_plan`` holds the latest target and both tours (node indices of that decision).
    """

    name = "hierarchical"

    def __init__(self, local_horizon: float = 1.25, cluster_cell: float = 1.0,
                 max_viewpoints: int = 8, exact_max: int = 12, commit: bool = True,
                 keep_fraction: float = 0.0, lam: float | None = 0.5) -> None:
        self.lam = lam
        self.commit = commit
        self.keep_fraction = keep_fraction
        self.local_horizon = local_horizon
        self.cluster_cell = cluster_cell
        self.max_viewpoints = max_viewpoints
        self.exact_max = exact_max

    def reset(self, sim: PlannerView) -> None:
        self.stats = {"decisions": 0, "replans": 0, "local": 0, "global": 0, "dropped": 0}
        self.last_plan: dict = {}
        self._target_key: int | None = None
        self._budget = 0
        self._gain0 = 0

    # ------------------------------------------------------------------ levels
    def _global(self, sim, dist, cand_far, adj):
        """Cluster representatives in the order of an open TSP from the robot."""
        g = sim.graph
        if len(cand_far) == 0:
            return np.zeros(0, dtype=np.int64)
        cell = self.cluster_cell * sim.config.sensor_range
        xy = g.coords[cand_far]
        cx = (xy[:, 0] // cell).astype(np.int64)
        cy = (xy[:, 1] // cell).astype(np.int64)
        cid = cy * 1_000_003 + cx
        reps = []
        for c in np.unique(cid):
            members = cand_far[cid == c]
            reps.append(int(members[np.lexsort((members, dist[members]))[0]]))
        reps = np.array(sorted(reps, key=lambda v: (dist[v], v)), dtype=np.int64)
        if len(reps) == 1:
            return reps
        D = dijkstra(adj, directed=True, indices=reps)[:, reps]
        cost = np.zeros((len(reps) + 1, len(reps) + 1))
        cost[0, 1:] = dist[reps]
        cost[1:, 1:] = D
        order = open_tour(cost, self.exact_max)
        return reps[np.array(order) - 1]

    def _local(self, sim, dist, cand_near, goal, adj):
        """Viewpoints covering the local frontiers, in tour order ending towards ``goal``."""
        g = sim.graph
        cfg = sim.config
        if len(cand_near) == 0:
            return []
        pts = sim.frontiers.points()
        reach = self.local_horizon * cfg.sensor_range + cfg.utility_range
        here = g.coords[sim.current].astype(np.int64)
        near = np.abs(pts - here).max(axis=1) <= reach
        pts = pts[near]
        if len(pts) == 0:
            return []
        vis = _visibility(sim.belief, g.coords[cand_near].astype(np.int64), pts,
                          float(cfg.utility_range))
        use_util = g.utility[cand_near] > 0
        min_gain = int(cfg.utility_threshold) if use_util.any() else 0
        covered = np.zeros(len(pts), dtype=bool)
        chosen: list[int] = []
        free = np.ones(len(cand_near), dtype=bool)
        d_near = dist[cand_near]
        while len(chosen) < self.max_viewpoints:
            gain = (vis & ~covered).sum(axis=1)
            gain[~free] = -1
            if self.lam is None:
                score = gain.astype(float)
            else:
                score = np.where(gain > min_gain, gain / (d_near + self.lam * cfg.sensor_range), -1.0)
            best = int(np.lexsort((cand_near, d_near, -gain, -score))[0])
            if gain[best] <= min_gain and (chosen or gain[best] <= 0):
                break
            chosen.append(best)
            free[best] = False
            covered |= vis[best]
        if not chosen:
            # Nothing seen by the line-of-sight test (rare): the nearest candidate.
            chosen = [int(np.lexsort((cand_near, d_near))[0])]
        vps = cand_near[chosen]
        if len(vps) == 1:
            return [int(vps[0])]
        nodes = list(vps) + ([int(goal)] if goal is not None else [])
        nodes = np.array(nodes, dtype=np.int64)
        D = dijkstra(adj, directed=True, indices=nodes)[:, nodes]
        cost = np.zeros((len(nodes) + 1, len(nodes) + 1))
        cost[0, 1:] = dist[nodes]
        cost[1:, 1:] = D
        order = open_tour(cost, 16, end_fixed=goal is not None)
        tour = [int(nodes[i - 1]) for i in order]
        if goal is not None:
            tour = tour[:-1]
        return tour

    # ------------------------------------------------------------------ decision
    def goal_node(self, sim: PlannerView) -> int | None:
        """The node the last decision was heading for (its kept target), or None."""
        if self._target_key is None:
            return None
        t = int(sim.graph.index_of_key[self._target_key])
        return t if t >= 0 else None

    def _reachable_candidates(self, sim: PlannerView):
        """(graph, adjacency, distances, predecessors, frontier candidates) from the robot's
        node, or None when no candidate is reachable; counts the decision."""
        g = sim.graph
        adj = g.adjacency()
        dist, pred = dijkstra(adj, directed=True, indices=sim.current, return_predecessors=True)
        cand = sim.frontier_candidates(np.isfinite(dist))
        if len(cand) == 0:
            return None
        self.stats["decisions"] += 1
        return g, adj, dist, pred, cand

    def plan(self, sim: PlannerView) -> int | None:
        found = self._reachable_candidates(sim)
        if found is None:
            return None
        g, adj, dist, pred, cand = found
        if self.commit and self._target_key is not None:
            t = int(g.index_of_key[self._target_key])
            gain = max(int(g.utility[t]), int(g.visible_frontiers[t])) if t >= 0 else 0
            if (t >= 0 and t in set(cand.tolist()) and self._budget > 0
                    and gain >= self.keep_fraction * self._gain0):
                self._budget -= 1
                return first_step_towards(pred, sim.current, t)
            if self._budget <= 0:
                self.stats["dropped"] += 1
            self._target_key = None
        horizon = self.local_horizon * sim.config.sensor_range
        local = dist[cand] <= horizon
        cand_near, cand_far = cand[local], cand[~local]
        reps = self._global(sim, dist, cand_far, adj)
        goal = int(reps[0]) if len(reps) else None
        tour = self._local(sim, dist, cand_near, goal, adj)
        self.stats["replans"] += 1
        if tour:
            self.stats["local"] += 1
            target = tour[0]
        else:
            self.stats["global"] += 1
            target = goal
        self.last_plan = {"target": target, "local_tour": tour, "global_tour": reps.tolist()}
        self._target_key = int(g.keys[target])
        hops, node = 0, int(target)
        while node != sim.current and node >= 0:
            node = int(pred[node])
            hops += 1
        self._gain0 = max(int(g.utility[target]), int(g.visible_frontiers[target]))
        self._budget = 2 * hops + 4  # decisions allowed to reach it (the graph may change)
        return first_step_towards(pred, sim.current, int(target))
