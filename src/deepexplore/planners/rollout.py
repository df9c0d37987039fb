"""Rollout planner: one step of policy improvement over the utility planner, by simulation.

At every decision the base planner ranks its candidate goals; the distinct first steps towards
the best ``candidates`` of them are tried, each in a copy of the episode that moves there and
lets the base planner finish the exploration on the true map; the first step with the shortest
total path wins (ties go to the base planner's own choice, so the planner is never worse than
its base on the rollouts it measured). This is the classic rollout algorithm (Bertsekas'
"rollout", one step of policy iteration with Monte-Carlo evaluation): its cost-to-go estimates
use the ground truth, so like the oracle it is *privileged* -- a teacher for imitation and a
yardstick, not a competitor of the belief-only planners. Its choices differ from the base's
only where the base's own future would be measurably shorter, which keeps them closer to what
a policy that sees the belief alone can imitate than the oracle's map-wide tour.

Cost: ``candidates`` rollouts of the rest of the episode per decision (~0.1-0.4 s on a
640 x 480 Dungeon map), so it is meant for labelling, not for real-time planning.
"""

from __future__ import annotations

import copy

from deepexplore.planners.base import first_step_towards
from deepexplore.planners.utility import UtilityFrontierPlanner
from deepexplore.sim.explorer import Explorer


class RolloutPlanner:
    """Best of the base planner's top first steps, judged by rollouts on the true map."""

    name = "rollout"

    def __init__(self, candidates: int = 4, potential_scale: float = 1.0, gain_scale: float = 1.0,
                 patience: int = 5, max_rollout_steps: int | None = None):
        if candidates < 1:
            raise ValueError(f"rollout candidates must be >= 1, got {candidates}")
        self.candidates = int(candidates)
        self.base_settings = dict(potential_scale=potential_scale, gain_scale=gain_scale, patience=patience)
        self.max_rollout_steps = max_rollout_steps

    def reset(self, sim: Explorer) -> None:
        self.base = UtilityFrontierPlanner(**self.base_settings)
        self.base.reset(sim)
        self.rollouts = 0
        self._goal: int | None = None

    def _first_steps(self, sim: Explorer) -> list[int]:
        """Distinct first steps towards the base planner's best goals, its own choice first."""
        ranked, _, pred = self.base.ranked_targets(sim)
        steps: list[int] = []
        self._goals: list[int] = []  # the goal each first step was found for
        for target in ranked:
            step = first_step_towards(pred, sim.current, int(target))
            if step not in steps:
                steps.append(step)
                self._goals.append(int(target))
                if len(steps) == self.candidates:
                    break
        return steps

    def goal_node(self, sim: Explorer) -> int | None:
        """The goal whose first step the last decision took (the base's own goal if it kept it)."""
        return self._goal

    def _rollout_length(self, sim: Explorer, step: int) -> float:
        """Total path of the episode if the robot moves to ``step`` and the base finishes it."""
        # The ground-truth map is read-only: share it instead of copying it per rollout.
        trial = copy.deepcopy(sim, memo={id(sim.map): sim.map})
        base = copy.deepcopy(self.base)  # with its blacklist and current goal
        trial.move_to(step)
        limit = trial.config.max_steps if self.max_rollout_steps is None else trial.steps + self.max_rollout_steps
        while not trial.done and trial.steps < limit:
            nxt = base.plan(trial)
            if nxt is None:
                break
            trial.move_to(nxt)
        self.rollouts += 1
        # An unfinished rollout is charged as if the rest cost the whole map again.
        return trial.travel_distance + (0.0 if trial.done else float(sum(trial.map.shape)) * 4)

    def plan(self, sim: Explorer) -> int | None:
        steps = self._first_steps(sim)
        if not steps:
            self._goal = None
            return self.base.plan(sim)
        if len(steps) > 1:
            lengths = [self._rollout_length(sim, s) for s in steps]
            best = min(range(len(steps)), key=lambda i: (lengths[i], i))
        else:
            best = 0
        own = self.base.plan(sim)  # keeps the base's goal / blacklist bookkeeping in step
        self._goal = self.base.goal_node(sim) if best == 0 else self._goals[best]
        return own if best == 0 else steps[best]
