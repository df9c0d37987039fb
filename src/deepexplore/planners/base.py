"""The planner interface and the episode loop every planner runs in."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Protocol, runtime_checkable

import numpy as np

from deepexplore.config import SimConfig, check_motion
from deepexplore.maps.gridmap import GridMap
from deepexplore.sim.explorer import Explorer

if TYPE_CHECKING:
    from deepexplore.sim.continuous import ContinuousResult


@runtime_checkable
class Planner(Protocol):
    """Observation in, next waypoint out.

    ``plan`` reads the simulator's current observation (belief, frontiers, informative graph;
    only the oracle also reads the ground truth) and returns the index of the next waypoint, a
    collision-free neighbour of ``sim.current``, or None when it sees nothing left to explore.
    """

    name: str

    def reset(self, sim: Explorer) -> None: ...

    def plan(self, sim: Explorer) -> int | None: ...


@dataclass
class EpisodeResult:
    map: str
    planner: str
    distance: float
    steps: int
    explored: float
    success: bool
    planning_ms: list[float] = field(repr=False, default_factory=list)
    trajectory: list[tuple[int, int]] = field(repr=False, default_factory=list)
    end_reason: str = ""
    setup_ms: float = 0.0  # planner.reset (the oracle plans its whole tour there)

    @property
    def planning_ms_median(self) -> float:
        return float(np.median(self.planning_ms)) if self.planning_ms else 0.0

    @property
    def planning_ms_p95(self) -> float:
        return float(np.percentile(self.planning_ms, 95)) if self.planning_ms else 0.0

    def record(self) -> dict:
        return {
            "map": self.map,
            "planner": self.planner,
            "distance": round(self.distance, 2),
            "steps": self.steps,
            "explored": round(self.explored, 5),
            "success": self.success,
            "planning_ms_median": round(self.planning_ms_median, 4),
        }


def run_episode(sim: Explorer, planner: Planner, max_steps: int | None = None,
                on_step=None) -> EpisodeResult:
    """Explore until done, until the planner gives up, or for ``max_steps`` decisions.

    Planning time covers the planner's decision and the simulator's graph/frontier update
    that the decision needs (the scan-and-update on arrival), i.e. the cost of one decision.
    """
    max_steps = sim.config.max_steps if max_steps is None else max_steps
    sim.reset()
    t_setup = time.perf_counter()
    planner.reset(sim)
    setup_ms = (time.perf_counter() - t_setup) * 1e3
    times: list[float] = []
    reason = "done"
    update_s = 0.0
    while not sim.done:
        if sim.steps >= max_steps:
            reason = "max_steps"
            break
        t0 = time.perf_counter()
        target = planner.plan(sim)
        times.append((time.perf_counter() - t0 + update_s) * 1e3)
        if target is None:
            reason = "no_target"
            break
        t1 = time.perf_counter()
        sim.move_to(int(target))
        update_s = time.perf_counter() - t1
        if on_step is not None:
            on_step(sim)
    return EpisodeResult(
        map=sim.map.name, planner=planner.name, distance=sim.travel_distance, steps=sim.steps,
        explored=sim.explored_ratio, success=sim.done, planning_ms=times,
        trajectory=list(sim.trajectory), end_reason=reason, setup_ms=setup_ms,
    )


def make_explorer(gridmap: GridMap, config: SimConfig, motion: str | None = None) -> Explorer:
    """The simulator for ``motion`` (default: ``config.motion``): an ``Explorer`` that decides
    on arrival at each node, or a ``ContinuousExplorer`` that drives and replans on a clock."""
    from deepexplore.sim.continuous import ContinuousExplorer  # it imports planners

    motion = config.motion if motion is None else check_motion(motion)
    return ContinuousExplorer(gridmap, config) if motion == "continuous" else Explorer(gridmap, config)


def play_episode(sim: Explorer, planner: Planner, max_steps: int | None = None,
                 on_step: Callable[[Explorer], None] | None = None) -> "EpisodeResult | ContinuousResult":
    """One episode of ``planner`` in ``sim``'s motion (build it with ``make_explorer``), as
    ``deepexplore explore`` and ``benchmark`` and training's evaluation all play it.

    An ``Explorer``: ``run_episode``, at most ``max_steps`` decisions -> ``EpisodeResult``. A
    ``ContinuousExplorer``: ``run_continuous_episode``, ``max_steps`` edges' worth of driving
    time -> ``ContinuousResult``. Both default to ``config.max_steps``; ``on_step(sim)`` is
    called after each decision (discrete) or replanning tick (continuous).
    """
    from deepexplore.sim.continuous import ContinuousExplorer, run_continuous_episode

    if isinstance(sim, ContinuousExplorer):
        return run_continuous_episode(sim, planner, max_steps=max_steps, on_step=on_step)
    return run_episode(sim, planner, max_steps, on_step=on_step)


def first_step_towards(pred: np.ndarray, source: int, target: int) -> int:
    """The first node after ``source`` on the shortest-path tree path to ``target``."""
    node = target
    while pred[node] != source:
        node = pred[node]
        if node < 0:
            raise ValueError(f"node {target} is not reachable from {source}")
    return int(node)
