"""The planner interface: observation in, next waypoint out."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from deepexplore.graph.lattice import first_step_towards
from deepexplore.sim.explorer import Explorer

__all__ = ["Planner", "first_step_towards"]


@runtime_checkable
class Planner(Protocol):
    """Observation in, next waypoint out.

    ``plan`` reads the simulator's current observation (belief, frontiers, informative graph;
    only the privileged planners -- oracle, rollout -- also read the ground truth, through
    ``sim.ground_truth``) and returns
    the index of the next waypoint, a collision-free neighbour of ``sim.current`` (any
    reachable node where ``sim.far_waypoints``), or None when it sees nothing left to explore.
    Episodes are run by :mod:`deepexplore.sim.episode`, never by a planner.
    """

    # Optional capabilities, as class attributes (False where a planner leaves them out; read
    # through ``planners.planners_with``): ``privileged = True`` reads ``sim.ground_truth``,
    # which a robot has not; ``discrete_only = True`` steps forks of the discrete simulator.
    name: str

    def reset(self, sim: Explorer) -> None: ...

    def plan(self, sim: Explorer) -> int | None: ...
