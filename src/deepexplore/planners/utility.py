"""Cost-utility frontier planner in the manner of explore_lite (Hörner 2016)."""

from __future__ import annotations

import math

import numpy as np

from deepexplore.graph.informative import frontier_gain
from deepexplore.planners.base import PlannerView, first_step_towards


class UtilityFrontierPlanner:
    """Minimise ``potential_scale * path_length - gain_scale * frontier_length`` over nodes.

    As in explore_lite both terms are lengths: the graph path in cells and the visible
    frontier as (frontier blocks x block size) cells. Unreachable goals are skipped, and a goal
    is blacklisted when ``patience`` decisions in a row bring the robot no closer to it
    (explore_lite's progress timeout), so the planner cannot stall on one goal.
    """

    name = "utility"

    def __init__(self, potential_scale: float = 3.0, gain_scale: float = 1.0, patience: int = 5):
        for key, value in (("potential_scale", potential_scale), ("gain_scale", gain_scale)):
            if isinstance(value, bool) or not isinstance(value, (int, float, np.number)) or not (
                    math.isfinite(value) and value >= 0):
                raise ValueError(f"{key} must be a finite number >= 0 (explore_lite's default: potential_scale 3, "
                                 f"gain_scale 1), got {value!r}")
        if isinstance(patience, bool) or not isinstance(patience, (int, np.integer)) or patience < 1:
            raise ValueError(f"patience must be a whole number >= 1 (decisions without progress before a goal "
                             f"is blacklisted), got {patience!r}")
        self.potential_scale = float(potential_scale)
        self.gain_scale = float(gain_scale)
        self.patience = int(patience)

    def reset(self, sim: PlannerView) -> None:
        self.blacklist: set[int] = set()
        self.goal_key: int | None = None
        self.best_dist = np.inf
        self.stalled = 0

    def ranked_targets(self, sim: PlannerView) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(candidate goal nodes, best first; graph distances and predecessors from the robot)."""
        g = sim.graph
        dist, pred = g.shortest_paths(sim.current)
        # Unreachable goals are skipped, not blacklisted: the graph may connect them later.
        allowed = np.isfinite(dist) & ~np.isin(g.keys[: g.n], list(self.blacklist))
        cand = sim.frontier_candidates(allowed)
        gain = frontier_gain(g, cand)
        cost = self.potential_scale * dist[cand] - self.gain_scale * gain * sim.frontiers.block
        return cand[np.argsort(cost, kind="stable")], dist, pred

    def goal_node(self, sim: PlannerView) -> int | None:
        """The goal of the last decision, or None."""
        if self.goal_key is None:
            return None
        t = int(sim.graph.index_of_key[self.goal_key])
        return t if t >= 0 else None

    def plan(self, sim: PlannerView) -> int | None:
        g = sim.graph
        ranked, dist, pred = self.ranked_targets(sim)
        if len(ranked) == 0:
            return None
        target = int(ranked[0])
        key = int(g.keys[target])
        if key != self.goal_key:
            self.goal_key, self.best_dist, self.stalled = key, dist[target], 0
        elif dist[target] < self.best_dist - 1e-9:
            self.best_dist, self.stalled = dist[target], 0
        else:
            self.stalled += 1
            if self.stalled >= self.patience:
                self.blacklist.add(key)
                self.goal_key = None
                return self.plan(sim)
        return first_step_towards(pred, sim.current, target)
