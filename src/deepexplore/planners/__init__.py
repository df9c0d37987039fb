"""Planners behind one interface: classical frontier planners, the oracle, the learned planner.

The names come from :mod:`deepexplore.planners.registry`; the planner classes (and ``Planner``,
the interface) are imported on first use, so importing this package loads no planner module
(nor torch): ``from deepexplore.planners import DRLPlanner`` imports ``planners.drl`` then.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from deepexplore.planners.registry import (
    PLANNER_FORM,
    PLANNERS,
    check_planner_motion,
    make_planner,
    parse_planner_spec,
    planner_factory,
    planners_with,
)

if TYPE_CHECKING:
    from deepexplore.planners.base import Planner
    from deepexplore.planners.drl import DRLPlanner
    from deepexplore.planners.dsvp import DSVPlanner
    from deepexplore.planners.hierarchical import HierarchicalPlanner
    from deepexplore.planners.nbvp import NBVPlanner
    from deepexplore.planners.nearest import NearestFrontierPlanner
    from deepexplore.planners.oracle import OraclePlanner
    from deepexplore.planners.rollout import RolloutPlanner
    from deepexplore.planners.tare_local import TareLocalPlanner
    from deepexplore.planners.utility import UtilityFrontierPlanner

# the public classes, by the module that defines each
_CLASSES = {
    "Planner": "base",
    "DRLPlanner": "drl",
    "DSVPlanner": "dsvp",
    "HierarchicalPlanner": "hierarchical",
    "NBVPlanner": "nbvp",
    "NearestFrontierPlanner": "nearest",
    "OraclePlanner": "oracle",
    "RolloutPlanner": "rollout",
    "TareLocalPlanner": "tare_local",
    "UtilityFrontierPlanner": "utility",
}


def __getattr__(name: str):
    if name in _CLASSES:
        value = getattr(importlib.import_module(f"{__name__}.{_CLASSES[name]}"), name)
    elif name == "DISCRETE_ONLY_PLANNERS":
        value = planners_with("discrete_only")
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_CLASSES) | {"DISCRETE_ONLY_PLANNERS"})


__all__ = ["DISCRETE_ONLY_PLANNERS", "DRLPlanner", "DSVPlanner", "HierarchicalPlanner", "NBVPlanner",
           "NearestFrontierPlanner", "OraclePlanner", "PLANNERS", "PLANNER_FORM", "Planner", "RolloutPlanner",
           "TareLocalPlanner", "UtilityFrontierPlanner", "check_planner_motion", "make_planner",
           "parse_planner_spec", "planner_factory", "planners_with"]
