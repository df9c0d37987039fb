"""Planners behind one interface: classical frontier planners, the oracle, the learned planner."""

from __future__ import annotations

import inspect
from functools import partial
from typing import Callable

from deepexplore.config import ENGINE_MOTION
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
from deepexplore.specs import Spec, SpecError, param_kind, parse_literal, parse_spec, parse_value

PLANNERS: dict[str, Callable[..., Planner]] = {
    "nearest": NearestFrontierPlanner,
    "oracle": OraclePlanner,
    "utility": UtilityFrontierPlanner,
    "drl": DRLPlanner,  # rarefied graph where the profile says so (large), dense otherwise
    "drl-dense": partial(DRLPlanner, rarefaction=False),  # the same model, never rarefied
    "hierarchical": HierarchicalPlanner,
    "rollout": RolloutPlanner,  # privileged (simulates the true map), a teacher / yardstick
    "nbvp": NBVPlanner,  # the paper's sampling baselines (issue 19): RRT next-best-view,
    "tare-local": TareLocalPlanner,  # TARE's local coverage planner alone,
    "dsvp": DSVPlanner,  # and the dual-stage viewpoint planner
}


def planners_with(capability: str) -> frozenset[str]:
    """The names of the registered planners whose class sets ``capability`` True: ``privileged``
    (reads the ground truth through ``sim.ground_truth``; a robot has none) or ``discrete_only``
    (simulates ahead on forks of the discrete simulator, which continuous motion has not)."""
    def cls(factory):
        return factory.func if isinstance(factory, partial) else factory
    return frozenset(name for name, factory in PLANNERS.items() if getattr(cls(factory), capability, False))


DISCRETE_ONLY_PLANNERS = planners_with("discrete_only")


def check_planner_motion(spec: str, motion: str) -> None:
    """Refuse a planner the motion cannot run, naming the fix (before any episode)."""
    name = parse_planner_spec(spec)[0]
    if motion == ENGINE_MOTION and name in planners_with("privileged"):
        raise ValueError(f"planner {spec!r} reads the ground truth, which the robot engine (motion engine, what a "
                         "robot runs) has not: use a belief-only planner, or the simulator (--motion continuous, "
                         "or discrete)")
    if motion != "discrete" and name in DISCRETE_ONLY_PLANNERS:
        raise ValueError(f"planner {spec!r} runs only in discrete motion (its rollouts step a copy of the "
                         f"discrete simulator), not in {motion} motion: use --motion discrete, a profile "
                         "whose motion is discrete (small), or another planner")


# The planner form of the grammar in deepexplore.specs: settings only, no plain values.
PLANNER_FORM = "NAME:KEY=VALUE[,KEY=VALUE...][:KEY=VALUE...] (or NAME alone)"


def _planner_spec(spec: str) -> Spec:
    parsed = parse_spec(spec, what="planner spec", form=PLANNER_FORM)
    if parsed.args:
        raise SpecError(parsed.args[0], "is not KEY=VALUE", spec, PLANNER_FORM, "planner spec")
    return parsed


def parse_planner_spec(spec: str) -> tuple[str, dict]:
    """``"utility:potential_scale=1.5:patience=3"`` -> ``("utility", {...})``.

    A spec is a planner name optionally followed by ``key=value`` settings of its constructor,
    separated by ``:`` or ``,`` (the grammar of :mod:`deepexplore.specs`), so that e.g. a DAgger
    teacher can be tuned from the command line. Values are Python literals (numbers,
    True/False, quoted strings; anything else is kept as a string); :func:`make_planner`
    also checks them against the constructor.
    """
    parsed = _planner_spec(spec)
    return parsed.name, {key: parse_literal(raw) for key, raw in parsed.settings.items()}


def _constructor_params(factory: Callable[..., Planner]) -> dict[str, inspect.Parameter]:
    target = factory.func if isinstance(factory, partial) else factory
    return {n: p for n, p in inspect.signature(target).parameters.items() if n != "self"}


def make_planner(name: str, **kwargs) -> Planner:
    """Build a planner by name or spec (see ``parse_planner_spec``); unknown names or settings
    are reported with the available ones.

    A spec's settings are read as the constructor's annotation or default says (see
    :func:`deepexplore.specs.param_kind`): a bool setting takes true/false (``7`` is refused,
    not taken as true), an int one a whole number, a float one any number; others any
    literal. Keyword arguments are passed as they are and override the spec's settings.
    """
    spec = _planner_spec(name)
    try:
        factory = PLANNERS[spec.name]
    except KeyError:
        raise ValueError(f"unknown planner {spec.name!r}; choose one of {', '.join(sorted(PLANNERS))}") from None
    params = _constructor_params(factory)
    unknown = sorted((set(spec.settings) | set(kwargs)) - set(params))
    if unknown:
        raise ValueError(f"planner {spec.name!r} has no setting {', '.join(unknown)}; "
                         f"its settings are: {', '.join(params) or '(none)'}")
    settings = {}
    for key, raw in spec.settings.items():
        kind, optional = param_kind(params[key])
        settings[key] = parse_value(raw, kind, key, optional=optional, spec=name,
                                    what="planner spec")
    settings.update(kwargs)
    return factory(**settings)


__all__ = ["DRLPlanner", "DSVPlanner", "NBVPlanner", "PLANNERS", "TareLocalPlanner", "RolloutPlanner",
           "NearestFrontierPlanner", "Planner", "UtilityFrontierPlanner", "make_planner", "parse_planner_spec"]
