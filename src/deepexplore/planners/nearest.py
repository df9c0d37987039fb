"""Nearest frontier (Yamauchi 1997) on the informative graph."""

from __future__ import annotations

import numpy as np

from deepexplore.planners.base import PlannerView, first_step_towards


class NearestFrontierPlanner:
    """Go to the candidate node with the shortest graph path, one edge at a time.

    Re-deciding at every node (rather than committing to a target) is the policy of the
    paper's "Nearest" baseline and of the fidelity reference in ``shared/reference``.
    """

    name = "nearest"
    _goal: int | None = None  # the last decision's target (also for users that never reset)

    def reset(self, sim: PlannerView) -> None:
        self._goal = None

    def target(self, sim: PlannerView) -> tuple[int, np.ndarray] | None:
        """The nearest candidate node and the shortest-path predecessors, or None."""
        dist, pred = sim.graph.shortest_paths(sim.current)
        cand = sim.frontier_candidates(np.isfinite(dist))
        if len(cand) == 0:
            return None
        return int(cand[np.argmin(dist[cand])]), pred

    def goal_node(self, sim: PlannerView) -> int | None:
        """The frontier node the last decision headed for, or None."""
        return self._goal

    def plan(self, sim: PlannerView) -> int | None:
        found = self.target(sim)
        self._goal = None if found is None else found[0]
        if found is None:
            return None
        target, pred = found
        return first_step_towards(pred, sim.current, target)
