"""Exploration on a real robot: the belief-only planning engine and its input grid.

``ExplorationEngine(EngineConfig(...)).update(grid, pose)`` -> :class:`Plan`; see
:mod:`deepexplore.online.engine` and docs/robot.md.
"""

from deepexplore.online.belief_state import BeliefState
from deepexplore.online.engine import ExplorationEngine
from deepexplore.online.engine_config import PRIVILEGED_PLANNERS, EngineConfig, Plan, parse_pose
from deepexplore.online.rosmap import load_occupancy_grid, ros_map_values
from deepexplore.online.simrobot import SimRobot
from deepexplore.sensing.occupancy import (
    GridError,
    OccupancyGrid,
    PlanningFrame,
    frame_covering,
    inflate,
    inflation_kernel,
    resample,
    ros_to_belief,
)

__all__ = ["BeliefState", "EngineConfig", "ExplorationEngine", "GridError", "OccupancyGrid", "PRIVILEGED_PLANNERS",
           "Plan", "PlanningFrame", "frame_covering", "inflate", "inflation_kernel", "load_occupancy_grid",
           "parse_pose", "resample", "ros_map_values", "ros_to_belief", "SimRobot"]
