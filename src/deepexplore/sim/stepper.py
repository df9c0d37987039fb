"""The episode core: one decision path, one end rule, one success test.

Every discrete episode advances through a :class:`Stepper`: the benchmark's
(:func:`deepexplore.sim.episode.run_discrete_episode`, and so DAgger's rollouts and training's
evaluation), the rollout teacher's look-ahead on copies of the simulator
(``planners/rollout.py``), and the gymnasium env (``sim/env.py``) that the SAC rollouts step.
What they share:

- **the decision path**, :func:`decide`, which the robot engine runs too
  (``online/engine.py``): the planner's waypoint; where it has none, the rescue lays anchor
  nodes up to the nearest frontier the robot can reach on the grid and the planner is asked
  again on that graph; where it still has none, the robot heads for the anchored node. Only the
  engine has a last resort beyond that (its grid fallback), because only the engine's graph is
  built from a grid that another program (SLAM) keeps changing;
- **the end rule**, :meth:`Stepper.end_reason`: ``"done"`` once the coverage criterion holds,
  ``"max_steps"`` at the decision budget, ``"no_target"`` once the decision path finds nothing
  the robot can reach;
- **the success test**: the coverage criterion, :meth:`deepexplore.config.SimConfig.covered`
  (``Explorer.done``), which the engine's loop (``online/closedloop.py``) applies to its own
  robot as well.

The continuous loop (``sim/episode.py``) decides through :func:`decide` as well (the rescue
where the robot is at a node), and keeps its own tick, since the robot drives a replanning
period at a time and is between nodes when it replans; it ends by the same coverage criterion.
"""

from __future__ import annotations

from typing import Callable, TypeVar

import numpy as np

from deepexplore.graph.lattice import first_step_towards
from deepexplore.sim.explorer import Explorer, MoveResult

__all__ = ["Stepper", "decide"]

T = TypeVar("T")


def decide(ask: Callable[[], T | None], rescue: Callable[[], int | None]) -> tuple[T | int | None, str]:
    """One decision: ``(choice, source)``.

    ``ask()`` is the planner's choice (None when it has none); ``rescue()`` lays anchor nodes up
    to the nearest frontier the robot can reach and returns the anchored node (None when no such
    frontier is left). Source ``"planner"`` (first answer, or the answer on the anchored graph),
    ``"rescue"`` (the anchored node itself), or ``"none"`` with choice None.
    """
    choice = ask()
    if choice is not None:
        return choice, "planner"
    anchored = rescue()
    if anchored is None:
        return None, "none"
    choice = ask()  # the planner sees the anchored graph
    if choice is not None:
        return choice, "planner"
    return anchored, "rescue"


class Stepper:
    """One discrete episode of ``planner`` on ``sim``, a decision at a time.

    ``sim`` is taken as it stands (the caller resets it, and the planner, when an episode
    starts: the rollout teacher steps a copy from the middle of one). ``max_steps`` is the
    budget on ``sim.steps`` (default ``config.max_steps``). ``planner`` may be None for a caller
    that chooses its own moves (the gym env) and uses only the end rule.
    """

    def __init__(self, sim: Explorer, planner=None, max_steps: int | None = None) -> None:
        self.sim = sim
        self.planner = planner
        self.max_steps = sim.config.max_steps if max_steps is None else int(max_steps)
        self.decisions = 0  # calls of choose(), the last one that found nothing included
        self.fallback_decisions = 0  # decisions the rescue made (the anchored node's first step)
        self._no_target = False

    # ------------------------------------------------------------------ end rule
    def end_reason(self) -> str | None:
        """Why the episode is over (``"done"``, ``"max_steps"``, ``"no_target"``), or None."""
        if self.sim.done:
            return "done"
        if self._no_target:
            return "no_target"
        if self.sim.steps >= self.max_steps:
            return "max_steps"
        return None

    def targets_left(self) -> bool:
        """Whether the decision path can still find something to see without asking a planner:
        a node the robot can reach on the graph that sees a frontier, or one the rescue anchors
        (laid now, so the next observation holds them). False ends the episode as
        ``"no_target"``."""
        sim = self.sim
        dist, _ = sim.graph.shortest_paths(sim.current)
        if len(sim.frontier_candidates(np.isfinite(dist[: sim.graph.n]))) or self._rescue() is not None:
            return True
        self._no_target = True
        return False

    # ------------------------------------------------------------------ decisions
    def choose(self) -> int | None:
        """The next neighbour to move to by :func:`decide`, or None (the episode then ends as
        ``"no_target"``). A rescue's anchored node is reached by its first edge from here."""
        sim = self.sim
        self.decisions += 1
        choice, source = decide(lambda: self.planner.plan(sim), self._rescue)
        if choice is None:
            self._no_target = True
            return None
        if source == "rescue":
            self.fallback_decisions += 1
            _, pred = sim.graph.shortest_paths(sim.current)
            return first_step_towards(pred, sim.current, int(choice))
        return int(choice)

    def advance(self, node: int) -> MoveResult:
        """Move to neighbour ``node``, scan and update."""
        return self.sim.move_to(int(node))

    def run(self, on_step: Callable[[Explorer], None] | None = None) -> str:
        """Decide and move until the episode is over; the end reason."""
        while (reason := self.end_reason()) is None:
            node = self.choose()
            if node is None:
                continue
            self.advance(node)
            if on_step is not None:
                on_step(self.sim)
        return reason

    def _rescue(self) -> int | None:
        node = self.sim.anchor_frontier()
        return None if node is None or node == self.sim.current else node
