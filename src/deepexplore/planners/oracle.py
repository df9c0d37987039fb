"""The oracle: a planner that knows the ground truth (a physical-limit baseline and a teacher).

``OraclePlanner`` plans a cover tour once per episode and executes it through known space.
Its pieces live where they belong: ``coverage_model`` (what each node's scan sees, as
bitsets), ``cover_tour`` (the set-cover / TSP search), ``tsp`` (the open-path solvers) and
``tour_bound`` (the lower bound its tours are judged against).
"""

from __future__ import annotations

import time

import numpy as np

from deepexplore.planners.base import first_step_towards
from deepexplore.planners.cover_tour import greedy_cover, plan_cover_tour, prune_on_route, reorder
from deepexplore.planners.coverage_model import CoverageModel
from deepexplore.planners.nearest import NearestFrontierPlanner
from deepexplore.sim.explorer import Explorer


class OraclePlanner:
    """Full-knowledge planner: a near-shortest tour that observes all remaining free space.

    It reads the ground truth (map, reachable cells, ground-truth graph), so it is not an
    exploration policy but a measure of the physical limit and a teacher for imitation.

    Plan (``reset``; again whenever the tour runs out before the map is done), by
    ``plan_cover_tour``:

    - Candidate viewpoints are the ground-truth graph's nodes (the robot can only ever stand,
      and scan, on those). ``CoverageModel`` scans from each with the simulator's own lidar
      kernel and keeps the reachable free cells it sees as a bitset, so predicted and real
      scans agree cell for cell; travel costs are ground-truth-graph shortest paths
      (``directed``, like the graph the robot moves on).
    - Cover: greedy set cover, counting what is already seen, until at most
      ``done_unknown_cells`` reachable cells stay unseen. One score per entry of ``lams``
      (``None``: plain new cells; a number: new cells / (cheapest insertion length + lam)),
      because which trade-off between gain and detour wins differs from map to map; a pick
      that finishes the cover on its own is taken at least cost. With ``path_aware`` the
      robot's scans at every node *along* the route count (it scans on arrival at each node),
      which is what makes far viewpoints redundant.
    - Prune viewpoints the route no longer needs (largest detour first), order them by an
      open-path TSP from the robot (exact Held-Karp up to ``tsp.EXACT_TSP_MAX`` viewpoints, else
      OR-Tools routing with guided local search for ``tsp_time`` s).
    - Improve: exchange descent (``swaps``: replace one or two viewpoints by one node) and a
      seeded (``seed``) large-neighbourhood search (``lns_iters`` destroy-1..3 /
      greedy-repair / prune / re-order steps, threshold accepting). Local search is where
      the tour gets close to its best; ``budget_s`` caps its wall-clock time so that huge
      maps still finish.

    Execution (``plan``): the robot moves on the informative graph, i.e. through known space
    only, so it never uses knowledge a real robot could not act on. Each decision first drops
    tour viewpoints that the rest of the route (from the real belief) no longer needs -- and
    repairs the tour by greedy insertion if the real scans fell short -- then heads for the
    first remaining viewpoint: along the planned ground-truth leg while its next node is a
    collision-free informative neighbour, else to the neighbour j minimising
    |cur->j| + d_GT(j, target) among those strictly closer to the target, else along the
    informative shortest path to the target (or to the known node that is closest to it),
    kept until reached. d_GT strictly decreases between such decisions, so the robot cannot
    loop; a target that still cannot be approached is dropped, and only if nothing plannable
    is left does it fall back to nearest-frontier steps. If another controller moves the
    robot (DAgger's learner), the rest of the tour is re-ordered from there.
    Deterministic: same map, same settings -> same tour (unless ``budget_s`` or, beyond
    ``EXACT_TSP_MAX`` viewpoints, the OR-Tools time limit cuts a search short).

    How far from optimal: every executed tour is feasible, so it is an UPPER bound of the
    shortest exploration for this robot; nothing here is exact. Greedy set cover alone is
    only ln(n)-approximate (for the number of viewpoints, not for tour length), the LNS is a
    heuristic, and the TSP is exact only up to ``EXACT_TSP_MAX`` viewpoints.
    ``tour_lower_bound`` gives a valid LOWER bound; the gap between the two bounds caps the
    oracle's distance from the optimum on a given map.
    """

    name = "oracle"
    privileged = True  # reads sim.ground_truth: the true map and its graph

    def __init__(self, tsp_time: float = 0.5, swaps: bool = True, lns_iters: int = 100,
                 path_aware: bool = True, lams=(None, 5.0, 20.0, 80.0), seed: int = 0,
                 directed: bool = True, budget_s: float = 8.0) -> None:
        self.directed = directed
        self.budget_s = budget_s
        self.tsp_time = tsp_time
        self.swaps = swaps
        self.lns_iters = lns_iters
        self.path_aware = path_aware
        self.lams = tuple(lams)
        self.seed = seed

    # ------------------------------------------------------------ episode
    def reset(self, sim: Explorer) -> None:
        t0 = time.perf_counter()
        self.model = CoverageModel(sim, self.directed)
        self.stats: dict = {"model_s": time.perf_counter() - t0, "replans": 0, "repairs": 0,
                            "deviations": 0, "fallback_steps": 0, "frontier_steps": 0,
                            "abandoned": 0, "displaced": 0}
        start = self._gt_current(sim)
        plan = self._plan(start, self.model.seen_bits(sim.belief))
        self.stats.update(planned_length=plan["length"], greedy_length=plan["greedy_length"],
                          viewpoints=len(plan["order"]), plan_s=plan["time_s"])
        self.tour: list[int] = list(plan["order"])
        self._commit: tuple[int, int] | None = None  # (target gt node, waypoint key)
        self._nearest = NearestFrontierPlanner()
        self._target: int | None = None
        self._target_steps = 0
        self._path: list[int] = []  # committed leg to the target (ground-truth nodes)
        self._last: int | None = None  # key of the node chosen last time

    def _plan(self, start: int, base: np.ndarray) -> dict:
        return plan_cover_tour(self.model, start, base, lams=self.lams, tsp_time=self.tsp_time,
                               swaps=self.swaps, lns_iters=self.lns_iters, seed=self.seed,
                               path_aware=self.path_aware, budget_s=self.budget_s)

    def _gt_current(self, sim: Explorer) -> int:
        return self.model.gt_index(int(sim.graph.keys[sim.current]))

    def plan(self, sim: Explorer) -> int | None:
        if sim.done:
            return None
        cur = self._gt_current(sim)
        seen = self.model.seen_bits(sim.belief)
        self._sync_with_robot(sim, cur, seen)
        self._prune_online(cur, seen)
        if not self.tour:
            self.stats["replans"] += 1
            plan = self._plan(cur, seen)
            self.tour = [v for v in plan["order"] if v != cur]
        while self.tour:
            target = self.tour[0]
            if target != self._target:
                self._target, self._target_steps, self._commit, self._path = target, 0, None, []
            self._target_steps += 1
            # A cap on decisions per target, so one that cannot be reached is given up, not chased.
            if self._target_steps <= 4 * self.model.gt.n:
                step = self._step_for(sim, cur, target)
                if step is not None:
                    self._last = int(sim.graph.keys[step])
                    return step
            self.tour.pop(0)  # cannot make progress towards it: give it up
            self._target = None
            self.stats["abandoned"] += 1
        # Nothing plannable is left although not done: explore like nearest-frontier.
        self.stats["frontier_steps"] += 1
        return self._nearest.plan(sim)

    def _sync_with_robot(self, sim: Explorer, cur: int, seen: np.ndarray) -> None:
        """Bring the tour and the committed leg up to date with where the robot now is."""
        self.tour = [v for v in self.tour if v != cur]
        if self._last is not None and self._last != int(sim.graph.keys[sim.current]):
            # Someone else moved the robot (e.g. the learner in DAgger): re-order the rest of
            # the tour from here (exact TSP, coverage checked) and forget the committed leg.
            self.stats["displaced"] += 1
            self._target, self._commit, self._path = None, None, []
            if self.tour:
                cand = np.nonzero(np.isfinite(self.model.D[cur]))[0]
                self.tour = reorder(self.model, cur, seen, self.tour, cand, 0.0)
        self._last = None
        if self._path and self._path[0] == cur:
            self._path.pop(0)
        elif self._path:
            self._path = []  # deviated from the committed leg

    def _step_for(self, sim: Explorer, cur: int, target: int) -> int | None:
        """Next node towards ``target``: along the planned leg if possible, else by ``_step_towards``."""
        step = None
        if self._commit is None:
            if not self._path:
                self._path = self.model.path_nodes(cur, target)[1:]
            step = self._follow_path(sim)
            if step is None:
                self._path = []
        if step is None:
            step = self._step_towards(sim, cur, target)
        return step

    def _head(self) -> tuple[int, list[int]] | None:
        return (self._target, list(self._path)) if self._path and self._target is not None else None

    def _follow_path(self, sim: Explorer) -> int | None:
        """The next node of the committed leg, if it is a collision-free informative neighbour."""
        if not self._path:
            return None
        g = sim.graph
        j = int(g.index_of_key[self.model.gt.keys[self._path[0]]])
        if j >= 0 and j != sim.current and g.is_neighbour(sim.current, j):
            return j
        self.stats["deviations"] += 1
        return None

    def _prune_online(self, cur: int, seen: np.ndarray) -> None:
        """Drop viewpoints the route no longer needs; extend the tour if it falls short."""
        m = self.model
        if not self.tour:
            return
        head = self._head()
        if m.route_unseen(cur, self.tour, seen, head=head) > m.thr:
            # The real scans differed from the plan: repair by greedy insertion.
            reach = np.isfinite(m.D[cur])
            self.tour = greedy_cover(m, cur, seen, np.nonzero(reach)[0], 20.0, self.tour, head=head)
            self.stats["repairs"] += 1
        self.tour = prune_on_route(m, cur, seen, self.tour, head=head)

    def _step_towards(self, sim: Explorer, cur: int, target: int) -> int | None:
        """Next informative neighbour towards ground-truth node ``target``, None if stuck.

        Main rule: the neighbour j minimising |cur->j| + d_GT(j, target) among those strictly
        closer (in d_GT) to the target. Fallback: the informative shortest path to the target,
        or to the known node with the best informative + ground-truth distance that is strictly
        closer to the target; that waypoint is kept until reached, so d_GT strictly decreases
        from one decision (or waypoint) to the next and the robot cannot loop.
        """
        m = self.model
        g = sim.graph
        D = m.D
        here = D[cur, target]
        if self._commit is not None:
            p = int(g.index_of_key[self._commit[1]])
            if self._commit[0] == target and p >= 0 and p != sim.current:
                dist, pred = g.shortest_paths(sim.current)
                if np.isfinite(dist[p]):
                    self.stats["fallback_steps"] += 1
                    return first_step_towards(pred, sim.current, p)
            self._commit = None
        nbrs = sim.neighbour_nodes()
        nbrs = nbrs[nbrs != sim.current]
        if len(nbrs):
            gj = m.gt.index_of_key[g.keys[nbrs]]
            d = D[gj, target]
            edge = np.hypot(*(g.coords[nbrs] - g.coords[sim.current]).T.astype(float))
            ok = d < here - 1e-9
            if ok.any():
                cost = np.where(ok, edge + d, np.inf)
                return int(nbrs[int(np.argmin(cost))])
        self.stats["fallback_steps"] += 1
        dist, pred = g.shortest_paths(sim.current)
        ti = int(g.index_of_key[m.gt.keys[target]])
        if ti >= 0 and ti != sim.current and np.isfinite(dist[ti]):
            self._commit = (target, int(g.keys[ti]))
            return first_step_towards(pred, sim.current, ti)
        known = np.nonzero(np.isfinite(dist))[0]
        known = known[known != sim.current]
        if len(known) == 0:
            return None
        dg = D[m.gt.index_of_key[g.keys[known]], target]
        better = dg < here - 1e-9
        if not better.any():
            return None
        val = np.where(better, dist[known] + dg, np.inf)
        p = int(known[int(np.argmin(val))])
        self._commit = (target, int(g.keys[p]))
        return first_step_towards(pred, sim.current, p)
