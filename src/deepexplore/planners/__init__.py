"""Planners behind one interface: classical frontier planners, the oracle, the learned planner."""

from __future__ import annotations

import ast
import inspect
from functools import partial
from typing import Callable

from deepexplore.planners.base import EpisodeResult, Planner, make_explorer, play_episode, run_episode
from deepexplore.planners.drl import DRLPlanner
from deepexplore.planners.hierarchical import HierarchicalPlanner
from deepexplore.planners.nearest import NearestFrontierPlanner
from deepexplore.planners.oracle import OraclePlanner
from deepexplore.planners.rollout import RolloutPlanner
from deepexplore.planners.utility import UtilityFrontierPlanner

PLANNERS: dict[str, Callable[..., Planner]] = {
    "nearest": NearestFrontierPlanner,
    "oracle": OraclePlanner,
    "utility": UtilityFrontierPlanner,
    "drl": DRLPlanner,  # rarefied graph where the profile says so (large), dense otherwise
    "drl-dense": partial(DRLPlanner, rarefaction=False),  # the same model, never rarefied
    "hierarchical": HierarchicalPlanner,
    "rollout": RolloutPlanner,  # privileged (simulates the true map), a teacher / yardstick
}


def parse_planner_spec(spec: str) -> tuple[str, dict]:
    """``"utility:potential_scale=1.5:patience=3"`` -> ``("utility", {...})``.

    A spec is a planner name optionally followed by ``:key=value`` settings of its constructor
    (values are Python literals: numbers, True/False, quoted strings; anything else is kept as
    a string), so that e.g. a DAgger teacher can be tuned from the command line.
    """
    name, *settings = spec.split(":")
    kwargs = {}
    for item in settings:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"bad planner setting {item!r} in {spec!r}; write NAME:KEY=VALUE[:KEY=VALUE...]")
        try:
            kwargs[key] = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            kwargs[key] = raw
    return name, kwargs


def make_planner(name: str, **kwargs) -> Planner:
    """Build a planner by name or spec (see ``parse_planner_spec``); unknown names or settings
    are reported with the available ones."""
    name, settings = parse_planner_spec(name)
    try:
        factory = PLANNERS[name]
    except KeyError:
        raise ValueError(f"unknown planner {name!r}; choose one of {', '.join(sorted(PLANNERS))}") from None
    settings.update(kwargs)
    target = factory.func if isinstance(factory, partial) else factory
    accepted = [p for p in inspect.signature(target).parameters if p != "self"]
    unknown = sorted(set(settings) - set(accepted))
    if unknown:
        raise ValueError(f"planner {name!r} has no setting {', '.join(unknown)}; "
                         f"its settings are: {', '.join(accepted) or '(none)'}")
    return factory(**settings)


__all__ = ["DRLPlanner", "PLANNERS", "RolloutPlanner", "EpisodeResult", "NearestFrontierPlanner", "Planner", "UtilityFrontierPlanner",
           "make_explorer", "make_planner", "parse_planner_spec", "play_episode", "run_episode"]
