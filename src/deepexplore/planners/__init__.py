"""Planners behind one interface: classical frontier planners, the oracle, the learned planner."""

from __future__ import annotations

from functools import partial
from typing import Callable

from deepexplore.planners.base import EpisodeResult, Planner, run_episode
from deepexplore.planners.drl import DRLPlanner
from deepexplore.planners.hierarchical import HierarchicalPlanner
from deepexplore.planners.nearest import NearestFrontierPlanner
from deepexplore.planners.oracle import OraclePlanner
from deepexplore.planners.utility import UtilityFrontierPlanner

PLANNERS: dict[str, Callable[..., Planner]] = {
    "nearest": NearestFrontierPlanner,
    "oracle": OraclePlanner,
    "utility": UtilityFrontierPlanner,
    "drl": DRLPlanner,  # rarefied graph where the profile says so (large), dense otherwise
    "drl-dense": partial(DRLPlanner, rarefaction=False),  # the same model, never rarefied
    "hierarchical": HierarchicalPlanner,
}


def make_planner(name: str, **kwargs) -> Planner:
    """Build a planner by name; unknown names list the available ones."""
    try:
        factory = PLANNERS[name]
    except KeyError:
        raise ValueError(f"unknown planner {name!r}; choose one of {', '.join(sorted(PLANNERS))}") from None
    return factory(**kwargs)


__all__ = ["DRLPlanner", "PLANNERS", "EpisodeResult", "NearestFrontierPlanner", "Planner", "UtilityFrontierPlanner",
           "make_planner", "run_episode"]
