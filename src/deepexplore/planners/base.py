"""The planner interface: observation in, next waypoint out."""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from deepexplore.config import SimConfig
from deepexplore.graph.informative import InformativeGraph
from deepexplore.graph.lattice import first_step_towards
from deepexplore.graph.observation import GraphObs
from deepexplore.sensing.frontiers import FrontierMap

if TYPE_CHECKING:
    from deepexplore.sim.explorer import Explorer

__all__ = ["Planner", "PlannerView", "first_step_towards"]


@runtime_checkable
class PlannerView(Protocol):
    """What a belief-only planner may read: the robot's belief, its frontiers, the informative
    graph and the robot's place on it, and the queries over them. The simulator's ``Explorer``
    and the robot engine's ``BeliefState`` both provide it (tests/test_planners.py checks both);
    the ground truth is not part of it (``sim.ground_truth``, read by the privileged planners
    alone, exists on the simulator only).
    """

    config: SimConfig
    belief: np.ndarray  # uint8 (H, W): OCCUPIED, UNKNOWN, FREE (sensing/belief.py)
    frontiers: FrontierMap
    graph: InformativeGraph
    current: int  # the robot's node
    position: tuple[int, int]  # the robot's cell (x, y)
    known_reachable: int
    # True where the robot drives to any reachable node (the continuous simulator, the robot
    # engine); False where a waypoint must be a neighbour of the robot's node.
    far_waypoints: bool

    def frontier_candidates(self, reachable: np.ndarray | None = None) -> np.ndarray: ...

    def neighbour_nodes(self) -> np.ndarray: ...

    def observation(self) -> GraphObs: ...

    def exhausted(self) -> bool: ...

    def known_free(self) -> np.ndarray: ...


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

    def reset(self, sim: PlannerView | Explorer) -> None: ...

    def plan(self, sim: PlannerView | Explorer) -> int | None: ...
