"""Rollout planner: one step of policy improvement over a base planner, by simulation.

At every decision the base planner's best few first steps are tried, each in a copy of the
episode that takes that step and lets the base planner finish the exploration on the true map;
the first step with the shortest total path wins (ties go to the base planner's own choice, so
the planner is never worse than its base on the rollouts it measured). This is the classic
rollout algorithm (Bertsekas' "rollout", one step of policy iteration with Monte-Carlo
evaluation): its cost-to-go estimates use the ground truth, so like the oracle it is
*privileged* -- a teacher for imitation and a yardstick, not a competitor of the belief-only
planners. Its choices differ from the base's only where the base's own future would be
measurably shorter, which keeps them closer to what a policy that sees the belief alone can
imitate than the oracle's map-wide tour.

Two kinds of base (``base``, a planner spec):

- a **goal-ranking planner** (``utility``, the default, with ``potential_scale=1.0``): the
  candidates are the first steps towards its best-ranked goals (``ranked_targets``);
- a **trained policy** (``drl:checkpoint=...``): the candidates are the policy's best slots at
  each fresh decision, and the rollout planner acts *through* the policy's own acting rules
  (``DRLPlanner``'s ``chooser`` hook: rescue, commitment and loop guard as the policy ships),
  only the slot is chosen by the rollouts. Improving on the learned policy itself, rather than
  on a classical planner, is what makes imitation of this teacher expert iteration.

Cost: ``candidates`` rollouts of the rest of the episode per decision (~0.1-0.4 s on a
640 x 480 Dungeon map), so it is meant for labelling, not for real-time planning.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch

from deepexplore.planners.base import first_step_towards
from deepexplore.planners.drl import Decision, DRLPlanner
from deepexplore.planners.registry import make_planner, parse_planner_spec
from deepexplore.sim.explorer import Explorer
from deepexplore.sim.stepper import Stepper


class _FirstSlot:
    """A chooser that takes ``slot`` at the first decision and the policy's own slot after it:
    a rollout of "this slot now, then the policy"."""

    def __init__(self, slot: int):
        self.slot: int | None = slot

    def reset(self, sim: Explorer) -> None:
        pass

    def __call__(self, sim: Explorer, decision: Decision) -> int:
        slot, self.slot = self.slot, None
        return decision.slot if slot is None else slot


def candidate_slots(decision: Decision, n: int) -> list[int]:
    """The slots a rollout tries at ``decision``: the policy's own slot first, then its next
    best by logit, up to ``n`` in all, valid (finite-logit) slots only."""
    logits = decision.logits
    order = [decision.slot] + [int(s) for s in torch.argsort(logits, descending=True) if int(s) != decision.slot]
    return [s for s in order[:n] if math.isfinite(float(logits[s]))]


class _RolloutChooser:
    """The DRL base's chooser: the best of the policy's top slots by rollouts. ``last`` keeps
    the latest decision's ``(decision, slots, lengths, chosen slot)`` for the soft targets."""

    def __init__(self, owner: "RolloutPlanner"):
        self.owner = owner
        self.last: tuple[Decision, list[int], list[float], int] | None = None

    def reset(self, sim: Explorer) -> None:
        self.last = None

    def __call__(self, sim: Explorer, decision: Decision) -> int:
        slots = candidate_slots(decision, self.owner.candidates)
        lengths = [self.owner._policy_rollout(sim, s) for s in slots] if len(slots) > 1 else [0.0]
        chosen = slots[min(range(len(slots)), key=lambda i: (lengths[i], i))]
        self.last = (decision, slots, lengths, chosen)
        return chosen


def improved_policy(logits: torch.Tensor, slots: list[int], lengths: list[float], temperature: float) -> np.ndarray:
    """The base policy re-weighted by its rollouts: ``pi(a) ∝ pi0(a) exp(-(L_a - min L) / T)``.

    ``pi0`` is the softmax of the base's ``logits``; ``L_a`` the rollout length of slot ``a``,
    the longest measured one for slots not rolled out (no rollout showed them any better).
    This is the KL-regularised step of policy improvement (the maximiser of
    ``E_pi[-L] - T KL(pi || pi0)``): near-ties keep the base's preferences, and only a rollout
    that is shorter by several ``T`` (cells) moves the mass. As a DAgger target it teaches what
    the rollouts found without flattening the ranking the base already had.
    """
    cost = np.full(logits.shape[0], max(lengths), dtype=np.float64)
    cost[slots] = lengths
    score = torch.log_softmax(logits.double(), -1).numpy() - (cost - min(lengths)) / temperature
    score = np.where(np.isfinite(score), score, -np.inf)
    p = np.exp(score - score.max())
    return (p / p.sum()).astype(np.float32)


class RolloutPlanner:
    """Best of the base planner's top first steps, judged by rollouts on the true map."""

    name = "rollout"
    privileged = True  # steps forks of the episode on the true map (sim.ground_truth.fork)
    discrete_only = True  # and those forks are of the discrete simulator

    def __init__(self, candidates: int = 4, base: str = "utility:potential_scale=1.0",
                 max_rollout_steps: int | None = None, temperature: float = 10.0):
        if candidates < 1:
            raise ValueError(f"rollout candidates must be >= 1, got {candidates}")
        if parse_planner_spec(base)[0] == "rollout":
            raise ValueError(f"rollout base {base!r} is itself a rollout planner: give a planner to improve on, "
                             "e.g. base=utility or base='drl:checkpoint=compact'")
        if not temperature > 0:
            raise ValueError(f"rollout temperature must be > 0 (cells of path), got {temperature}")
        self.candidates = int(candidates)
        self.temperature = float(temperature)
        self.base_spec = base
        self.max_rollout_steps = max_rollout_steps
        self._make_base = lambda: make_planner(base)
        self.base = self._make_base()  # a policy base loads its checkpoint once, here
        self.policy_base = isinstance(self.base, DRLPlanner)
        if not self.policy_base and not hasattr(self.base, "ranked_targets"):
            raise ValueError(f"rollout base {base!r} neither ranks goals (ranked_targets) nor is a trained "
                             "policy: use base=utility or base='drl:checkpoint=PATH'")
        if self.policy_base:
            self._chooser = _RolloutChooser(self)
            self.base.chooser = self._chooser

    def reset(self, sim: Explorer) -> None:
        if not self.policy_base:
            self.base = self._make_base()  # a fresh blacklist and goal per episode
        self.base.reset(sim)
        self.rollouts = 0
        self._goal: int | None = None

    def release(self) -> None:
        """Drop a policy base's kept waypoint, so that the next decision is made afresh (a DAgger
        teacher labelling the states of another planner's trajectory)."""
        if self.policy_base:
            self.base.release()

    def slot_targets(self, obs, label: int) -> np.ndarray:
        """A DAgger target over ``obs``'s slots for the step labelled ``label``: with a policy
        base whose last decision was made on these slots and picked ``label``, that
        decision's :func:`improved_policy` (temperature ``temperature``); otherwise (a goal-
        ranking base, or a step that a rule other than the decision chose) one-hot."""
        width = obs.neighbors.shape[1]
        last = self._chooser.last if self.policy_base else None
        if last is not None:
            decision, slots, lengths, chosen = last
            cur = int(obs.current)
            same = (chosen == label and decision.obs.neighbors.shape[1] == width
                    and np.array_equal(decision.obs.neighbors[int(decision.obs.current)], obs.neighbors[cur]))
            if same:
                return improved_policy(decision.logits, slots, lengths, self.temperature)
        onehot = np.zeros(width, dtype=np.float32)
        onehot[label] = 1.0
        return onehot

    def goal_node(self, sim: Explorer) -> int | None:
        """The goal whose first step the last decision took (the base's own goal if it kept it)."""
        return self.base.goal_node(sim) if self.policy_base else self._goal

    # ------------------------------------------------------------------ rollouts
    def _finish(self, trial: Explorer, runner) -> float:
        """Let ``runner`` finish ``trial`` as the benchmark plays it; the episode's total path."""
        limit = None if self.max_rollout_steps is None else trial.steps + self.max_rollout_steps
        Stepper(trial, runner, max_steps=limit).run()
        self.rollouts += 1
        # An unfinished rollout is charged as if the rest cost the whole map again.
        return trial.travel_distance + (0.0 if trial.done else float(sum(trial.map.shape)) * 4)

    @staticmethod
    def _trial(sim: Explorer) -> Explorer:
        return sim.ground_truth.fork()

    def _policy_rollout(self, sim: Explorer, slot: int) -> float:
        """Total path if the policy base takes ``slot`` at this decision and acts greedily after."""
        base = self.base
        # The copy shares the network (read-only) and replays this decision with the slot forced.
        shared = {id(base.policy): base.policy, id(base._forward): base._forward,
                  id(base.chooser): _FirstSlot(slot)}
        return self._finish(self._trial(sim), copy.deepcopy(base, memo=shared))

    def _first_steps(self, sim: Explorer) -> list[int]:
        """Distinct first steps towards a goal-ranking base's best goals, its own choice first."""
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

    def _step_rollout(self, sim: Explorer, step: int) -> float:
        """Total path if the robot moves to ``step`` and a goal-ranking base finishes it."""
        trial = self._trial(sim)
        trial.move_to(step)
        return self._finish(trial, copy.deepcopy(self.base))  # with its blacklist and current goal

    def plan(self, sim: Explorer) -> int | None:
        if self.policy_base:
            self._chooser.last = None
            return self.base.plan(sim)  # the rollouts run in its chooser, at fresh decisions
        steps = self._first_steps(sim)
        if not steps:
            self._goal = None
            return self.base.plan(sim)
        if len(steps) > 1:
            lengths = [self._step_rollout(sim, s) for s in steps]
            best = min(range(len(steps)), key=lambda i: (lengths[i], i))
        else:
            best = 0
        own = self.base.plan(sim)  # keeps the base's goal / blacklist bookkeeping in step
        self._goal = self.base.goal_node(sim) if best == 0 else self._goals[best]
        return own if best == 0 else steps[best]
