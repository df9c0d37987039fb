"""Nearest frontier (Yamauchi 1997) on the informative graph."""

from __future__ import annotations

import numpy as np

from deepexplore.planners.base import first_step_towards
from deepexplore.sim.explorer import Explorer


def frontier_candidates(sim: Explorer, reachable: np.ndarray | None = None) -> np.ndarray:
    """Nodes worth going to: utility > 0, else (to finish off) any node still seeing a frontier.

    The fallback matters only at the very end, when the last few unknown pockets are seen by
    fewer frontier blocks than the utility threshold but the done criterion is not yet met.
    ``reachable`` (a node mask) restricts both tiers, so that unreachable utility never hides
    reachable frontiers.
    """
    g = sim.graph
    ok = np.ones(g.n, dtype=bool) if reachable is None else reachable.copy()
    ok[sim.current] = False
    cand = ok & (g.utility[: g.n] > 0)
    if not cand.any():
        cand = ok & (g.visible_frontiers[: g.n] > 0)
    return np.nonzero(cand)[0]


class NearestFrontierPlanner:
    """Go to the candidate node with the shortest graph path, one edge at a time.

    Re-deciding at every node (rather than committing to a target) is the policy of the
    paper's "Nearest" baseline and of the fidelity reference in ``shared/reference``.
    """

    name = "nearest"
    _goal: int | None = None  # the last decision's target (also for users that never reset)

    def reset(self, sim: Explorer) -> None:
        self._goal = None

    def target(self, sim: Explorer) -> tuple[int, np.ndarray] | None:
        """The nearest candidate node and the shortest-path predecessors, or None."""
        dist, pred = sim.graph.shortest_paths(sim.current)
        cand = frontier_candidates(sim, np.isfinite(dist))
        if len(cand) == 0:
            return None
        return int(cand[np.argmin(dist[cand])]), pred

    def goal_node(self, sim: Explorer) -> int | None:
        """The frontier node the last decision headed for, or None."""
        return self._goal

    def plan(self, sim: Explorer) -> int | None:
        found = self.target(sim)
        self._goal = None if found is None else found[0]
        if found is None:
            return None
        target, pred = found
        return first_step_towards(pred, sim.current, target)
