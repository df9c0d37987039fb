"""TARE's local planner on its own (Cao et al., RSS 2021), the paper's "TARE Local" baseline.

TARE plans at two levels; its local level, which the paper benchmarks alone in Table I, solves a
coverage problem inside a local horizon around the robot at every planning step:

1. **Viewpoint candidates**: the points of a lattice over the local horizon that lie in free
   space. Here they are the informative graph's lattice nodes inside the horizon box (the
   graph's lattice *is* such a viewpoint lattice), reachable on the graph, restricted to the
   frontier candidates (``frontier_candidates``: nodes that see frontiers) since only those can
   cover anything.
2. **Coverage**: a viewpoint covers the frontier points within its coverage range and in line
   of sight; here the utility range and the Bresenham test of node utility
   (:func:`deepexplore.planners.hierarchical._visibility`, the same kernel as the hierarchical
   planner). TARE covers surfaces and frontiers in 3-D; in 2-D the frontier cells are what is
   left to cover.
3. **Randomised greedy selection** (TARE's ``SelectViewPoint``): repeatedly pick, uniformly at
   random among the ``sample_range`` candidates that cover the most uncovered points, one
   viewpoint, until no candidate adds more than the utility threshold. Iteration 0 takes the
   single best each time (the plain greedy cover), so the plain greedy set is always a
   contender; the others are random.
4. **Tour**: an exact open TSP (Held-Karp through :func:`deepexplore.planners.tsp.open_tour`,
   the hierarchical planner's solver) from the robot through the chosen viewpoints that *ends
   at the exit*, the point where the global path leaves the local horizon. Steps 3-4 are
   repeated ``iterations`` times and the shortest tour is kept (TARE's
   ``kLocalPathOptimizationItrMax``).

The robot goes one graph edge along the way to the tour's first viewpoint, and everything is
solved again at the next decision: no commitment, unlike the ``hierarchical`` planner, which
keeps its target until it is reached (see its docstring for why it needs to).

**Warm start, momentum, loop guard.** The previous decision's viewpoints that are still
candidates, completed greedily into a cover, are the first contender of each decision; a
random set replaces them only with a strictly shorter tour, so that successive decisions do not
swap equally good tours. The global goal (hence the exit) is kept while it is still a frontier
candidate outside the horizon, in the spirit of TARE's momentum (``kUseMomentum``: the global
path keeps the robot's direction). Neither was enough on Dungeon test map img_4972: the exit
flipped sides as clusters entered and left the horizon, each flip reversed the local tour, and
the robot shuttled between two nodes until the 256-decision limit (8062 px, 92 % explored).
So a loop guard ends loops: when a decision would repeat a move (the same node, the same next
node) made within the last ``LOOP_WINDOW`` = 12 decisions (A, B, A, B shuttles; a three-node
cycle on generated:10100090), the target of that decision is held until it is reached, stops
being a candidate, or 2 x its hops + 4 decisions pass (``stats["guard"]`` counts these; every
other decision is replanned). TARE itself avoids such shuttles on the
motion level (momentum, a look-ahead point along its path); these three rules are our 2-D,
one-edge-per-decision counterpart.

Parameters and their source (tare_planner, github.com/caochao39/tare_planner,
``src/tare_planner/config/indoor.yaml``):

- ``horizon = 2.0`` sensor ranges (half-width of the local horizon box): the viewpoint lattice
  is ``viewpoint_manager/number_x`` x ``resolution_x`` = 50 x 0.6 m = 30 m wide, i.e. +-15 m
  for a ``kSensorRange`` of 7.5 m. 2-D choice: lengths are in sensor ranges so that the small
  (80 px) and large (20 m) profiles behave alike.
- ``sample_range = 3`` (``kGreedyViewPointSampleRange``), ``iterations = 10``
  (``kLocalPathOptimizationItrMax``).
- ``max_viewpoints = 12`` caps a cover (TARE has no cap; the exact TSP needs one, and 12 + the
  exit stays well inside Held-Karp's range), ``cluster_cell = 1.0`` sensor range and
  ``exact_max = 12`` are the hierarchical planner's global-level settings.

``seed`` seeds the random selection in ``reset``; the same seed gives the same run.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse.csgraph import dijkstra

from deepexplore.planners.base import PlannerView, first_step_towards
from deepexplore.planners.hierarchical import HierarchicalPlanner, _visibility
from deepexplore.planners.rrt import check_positive
from deepexplore.planners.tsp import open_tour, path_length

#: Decisions the loop guard looks back over for a repeated move (see the module docstring).
LOOP_WINDOW = 12
#: Upper bound of ``iterations`` (randomised greedy covers per decision, TARE's default 10):
#: 10**9 never finishes a decision.
MAX_ITERATIONS = 1_000


class TareLocalPlanner(HierarchicalPlanner):
    """TARE's local coverage planner, replanned at every decision (see the module docstring)."""

    name = "tare-local"

    def __init__(self, horizon: float = 2.0, sample_range: int = 3, iterations: int = 10,
                 max_viewpoints: int = 12, cluster_cell: float = 1.0, exact_max: int = 12,
                 seed: int = 0) -> None:
        check_positive("horizon", horizon)
        check_positive("sample_range", sample_range, integer=True)
        check_positive("iterations", iterations, integer=True)
        if iterations > MAX_ITERATIONS:
            raise ValueError(f"iterations must be at most MAX_ITERATIONS = {MAX_ITERATIONS:,} (randomised viewpoint "
                             f"covers per decision; the default is 10), got {iterations!r}")
        check_positive("max_viewpoints", max_viewpoints, integer=True)
        check_positive("cluster_cell", cluster_cell)
        check_positive("exact_max", exact_max, integer=True)
        if max_viewpoints > 15:
            raise ValueError(f"max_viewpoints must be between 1 and 15 (the exact local TSP holds the "
                             f"viewpoints and the exit), got {max_viewpoints}")
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
            raise ValueError(f"seed must be a whole number >= 0, got {seed!r}")
        super().__init__(cluster_cell=cluster_cell, max_viewpoints=int(max_viewpoints),
                         exact_max=int(exact_max), commit=False)
        self.horizon = float(horizon)
        self.sample_range = int(sample_range)
        self.iterations = int(iterations)
        self.seed = int(seed)
        self.reset(None)

    def reset(self, sim: PlannerView | None) -> None:
        super().reset(sim)
        self.rng = np.random.default_rng(self.seed)
        self._goal: int | None = None
        self._prev_keys: list[int] = []
        self._global_key: int | None = None
        self._history: list[tuple[int, int]] = []  # (node key, next node key) of each decision
        self._hold: list[int] | None = None  # [target key, decisions left] while the loop guard holds
        self.stats["guard"] = 0

    def goal_node(self, sim: PlannerView) -> int | None:
        """The first viewpoint of the last local tour (or the exit), or None."""
        return self._goal

    # ------------------------------------------------------------------ local level
    def _select(self, vis: np.ndarray, min_gain: int, greedy: bool, start: list[int] | None = None) -> list[int]:
        """One randomised greedy cover: indices of the chosen candidates, in pick order, after
        the candidates ``start`` (kept as they are)."""
        chosen: list[int] = list(start or [])[: self.max_viewpoints]
        covered = vis[chosen].any(axis=0) if chosen else np.zeros(vis.shape[1], dtype=bool)
        free = np.ones(vis.shape[0], dtype=bool)
        free[chosen] = False
        while len(chosen) < self.max_viewpoints:
            gain = (vis & ~covered).sum(axis=1)
            gain[~free] = -1
            ok = np.nonzero(gain > min_gain)[0]
            if len(ok) == 0:
                break
            top = ok[np.lexsort((ok, -gain[ok]))][: 1 if greedy else self.sample_range]
            pick = int(top[0] if greedy else top[self.rng.integers(len(top))])
            chosen.append(pick)
            free[pick] = False
            covered |= vis[pick]
        return chosen

    def local_tour(self, sim: PlannerView, dist: np.ndarray, cand_near: np.ndarray, exit_node: int | None,
                   adj) -> list[int]:
        """The shortest of ``iterations`` covering tours of the local frontier, ending at
        ``exit_node`` (free-ended when None); node indices, the exit excluded."""
        g = sim.graph
        cfg = sim.config
        if len(cand_near) == 0:
            return []
        pts = sim.frontiers.points()
        reach = self.horizon * cfg.sensor_range + cfg.utility_range
        here = g.coords[sim.current].astype(np.int64)
        pts = pts[np.abs(pts - here).max(axis=1) <= reach]
        if len(pts) == 0:
            return []
        vis = _visibility(sim.belief, g.coords[cand_near].astype(np.int64), pts, float(cfg.utility_range))
        min_gain = int(cfg.utility_threshold) if (g.utility[cand_near] > 0).any() else 0
        sets: list[tuple[int, ...]] = []
        # The previous decision's viewpoints that are still candidates, completed greedily to a
        # cover: the first contender, so that a tie keeps the previous tour (see the module
        # docstring, "Warm start").
        index = {int(k): i for i, k in enumerate(g.keys[cand_near])}
        prev = [index[k] for k in self._prev_keys if k in index]
        if prev:
            sets.append(tuple(sorted(self._select(vis, min_gain, greedy=True, start=prev))))
        for it in range(self.iterations):
            chosen = tuple(sorted(self._select(vis, min_gain, greedy=(it == 0))))
            if chosen and chosen not in sets:
                sets.append(chosen)
        if not sets:
            # Below the threshold everywhere (the end game): the nearest candidate.
            return [int(cand_near[np.lexsort((cand_near, dist[cand_near]))[0]])]
        nodes_all = {int(cand_near[i]) for s in sets for i in s} | ({exit_node} if exit_node is not None else set())
        nodes_all = sorted(nodes_all)
        nodes_all = np.array(nodes_all, dtype=np.int64)
        D_all = dijkstra(adj, directed=True, indices=nodes_all)[:, nodes_all]
        pos = {int(v): i for i, v in enumerate(nodes_all)}
        best, best_len = None, np.inf
        for s in sets:
            nodes = [int(cand_near[i]) for i in s] + ([int(exit_node)] if exit_node is not None else [])
            ix = np.array([pos[v] for v in nodes])
            cost = np.zeros((len(nodes) + 1, len(nodes) + 1))
            cost[0, 1:] = dist[nodes]
            cost[1:, 1:] = D_all[np.ix_(ix, ix)]
            order = open_tour(cost, 16, end_fixed=exit_node is not None)
            length = path_length(cost, 0, order)
            if length < best_len - 1e-9:
                best, best_len = [nodes[i - 1] for i in order], length
        if best is None:
            # No tour is finite: the graph is directed, and anchor nodes (doors joined, rescues)
            # can leave a chosen viewpoint unreachable from another. The nearest candidate then.
            return [int(cand_near[np.lexsort((cand_near, dist[cand_near]))[0]])]
        if exit_node is not None:
            best = best[:-1]
        self._prev_keys = [int(g.keys[v]) for v in best]
        return best

    def exit_node(self, sim: PlannerView, pred: np.ndarray, goal: int | None) -> int | None:
        """The last node inside the horizon box on the graph's shortest path to ``goal``."""
        if goal is None:
            return None
        g = sim.graph
        half = self.horizon * sim.config.sensor_range
        here = g.coords[sim.current]
        node = int(goal)
        path = [node]
        while node != sim.current and node >= 0:
            node = int(pred[node])
            path.append(node)
        for v in reversed(path):  # from the robot outwards: the first node outside ends it
            if np.abs(g.coords[v] - here).max() > half:
                break
            last = v
        return None if last == sim.current else int(last)

    # ------------------------------------------------------------------ decision
    def plan(self, sim: PlannerView) -> int | None:
        found = self._reachable_candidates(sim)
        if found is None:
            return None
        g, adj, dist, pred, cand = found
        here = int(g.keys[sim.current])
        if self._hold is not None:
            t = int(g.index_of_key[self._hold[0]])
            self._hold[1] -= 1
            if t >= 0 and t != sim.current and self._hold[1] >= 0 and t in set(cand.tolist()):
                step = first_step_towards(pred, sim.current, t)
                self._history.append((here, int(g.keys[step])))
                return step
            self._hold = None
        self.stats["replans"] += 1
        half = self.horizon * sim.config.sensor_range
        inside = np.abs(g.coords[cand] - g.coords[sim.current]).max(axis=1) <= half
        cand_near, cand_far = cand[inside], cand[~inside]
        reps = self._global(sim, dist, cand_far, adj)
        goal = int(reps[0]) if len(reps) else None
        # Momentum: keep the previous global goal while it is still a frontier candidate outside
        # the horizon (see the module docstring, "Warm start").
        kept = int(g.index_of_key[self._global_key]) if self._global_key is not None else -1
        if kept >= 0 and kept in set(cand_far.tolist()):
            goal = kept
        self._global_key = None if goal is None else int(g.keys[goal])
        exit_node = self.exit_node(sim, pred, goal)
        tour = self.local_tour(sim, dist, cand_near, exit_node, adj)
        if tour:
            self.stats["local"] += 1
            target = tour[0]
        else:
            self.stats["global"] += 1
            target = exit_node if exit_node is not None else goal
        self.last_plan = {"target": target, "local_tour": tour, "exit": exit_node, "global_tour": reps.tolist()}
        self._goal = int(target)
        step = first_step_towards(pred, sim.current, int(target))
        move = (here, int(g.keys[step]))
        if move in self._history[-LOOP_WINDOW:]:
            # The same move from the same node again within the window: the robot is going round
            # a loop (A, B, A, B or longer); hold this target until it is reached (loop guard).
            self.stats["guard"] += 1
            hops, v = 0, int(target)
            while v != sim.current and v >= 0:
                v = int(pred[v])
                hops += 1
            self._hold = [int(g.keys[target]), 2 * hops + 4]
        self._history.append(move)
        return step
