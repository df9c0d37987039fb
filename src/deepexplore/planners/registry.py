"""The planner registry: names to planner classes, a planner's module imported only when asked for.

Each name maps to ``"module:Class"`` and the constructor settings its variant fixes
(``drl-dense`` is the ``drl`` class with ``rarefaction=False``). Nothing here imports a planner
module at import time, so that any module may import the registry (the CLI at import, the
rollout planner for its base planner) without loading torch or building an import circle:
:func:`planner_factory` imports a planner's module the first time the planner is made, listed
by class (``PLANNERS[name]``) or asked about its capabilities (:func:`planners_with`).
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Iterator, Mapping
from functools import cache, partial
from typing import TYPE_CHECKING

from deepexplore.config import ENGINE_MOTION
from deepexplore.specs import Spec, SpecError, parse_spec, typed_settings

if TYPE_CHECKING:
    from deepexplore.planners.base import Planner

# name -> ("module:Class", the settings the name fixes)
_ENTRIES: dict[str, tuple[str, dict]] = {
    "nearest": ("deepexplore.planners.nearest:NearestFrontierPlanner", {}),
    "oracle": ("deepexplore.planners.oracle:OraclePlanner", {}),
    "utility": ("deepexplore.planners.utility:UtilityFrontierPlanner", {}),
    # rarefied graph where the profile says so (large), dense otherwise
    "drl": ("deepexplore.planners.drl:DRLPlanner", {}),
    "drl-dense": ("deepexplore.planners.drl:DRLPlanner", {"rarefaction": False}),  # the same model, never rarefied
    # the CNN baseline (Table I's "CNN"): a CNN over belief images choosing among frontier nodes
    "cnn": ("deepexplore.planners.cnn:CNNPlanner", {}),
    "hierarchical": ("deepexplore.planners.hierarchical:HierarchicalPlanner", {}),
    # privileged (simulates the true map), a teacher / yardstick
    "rollout": ("deepexplore.planners.rollout:RolloutPlanner", {}),
    # the paper's sampling baselines (issue 19): RRT next-best-view, TARE's local coverage planner
    # alone, and the dual-stage viewpoint planner
    "nbvp": ("deepexplore.planners.nbvp:NBVPlanner", {}),
    "tare-local": ("deepexplore.planners.tare_local:TareLocalPlanner", {}),
    "dsvp": ("deepexplore.planners.dsvp:DSVPlanner", {}),
}


def load_class(target: str) -> type:
    """``"package.module:Class"`` -> the class, importing its module."""
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


@cache
def planner_factory(name: str) -> Callable[..., Planner]:
    """The registered planner ``name``'s constructor: its class, or the class with the settings
    its variant fixes (a ``functools.partial``). Raises ``KeyError`` for an unknown name."""
    target, fixed = _ENTRIES[name]
    cls = load_class(target)
    return partial(cls, **fixed) if fixed else cls


class _Registry(Mapping[str, Callable[..., "Planner"]]):
    """``PLANNERS``: a read-only mapping of every planner name to its factory; the names are
    known without importing anything, a factory is imported when it is looked up."""

    def __getitem__(self, name: str) -> Callable[..., Planner]:
        if name not in _ENTRIES:
            raise KeyError(name)
        return planner_factory(name)

    def __iter__(self) -> Iterator[str]:
        return iter(_ENTRIES)

    def __len__(self) -> int:
        return len(_ENTRIES)

    def __contains__(self, name: object) -> bool:
        return name in _ENTRIES

    def __repr__(self) -> str:
        return f"PLANNERS({', '.join(_ENTRIES)})"


PLANNERS: Mapping[str, Callable[..., Planner]] = _Registry()


def _class(factory: Callable[..., Planner]) -> type:
    return factory.func if isinstance(factory, partial) else factory


@cache
def planners_with(capability: str) -> frozenset[str]:
    """The names of the registered planners whose class sets ``capability`` True: ``privileged``
    (reads the ground truth through ``sim.ground_truth``; a robot has none) or ``discrete_only``
    (simulates ahead on forks of the discrete simulator, which continuous motion has not).
    Imports every planner's module (the capabilities are class attributes)."""
    return frozenset(name for name, factory in PLANNERS.items() if getattr(_class(factory), capability, False))


def check_planner_motion(spec: str, motion: str) -> None:
    """Refuse a planner the motion cannot run, naming the fix (before any episode)."""
    name = parse_planner_spec(spec)[0]
    if motion == ENGINE_MOTION and name in planners_with("privileged"):
        raise ValueError(f"planner {spec!r} reads the ground truth, which the robot engine (motion engine, what a "
                         "robot runs) has not: use a belief-only planner, or the simulator (--motion continuous, "
                         "or discrete)")
    if motion != "discrete" and name in planners_with("discrete_only"):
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
    True/False, quoted strings; anything else is kept as a string): the rule of
    :func:`deepexplore.specs.typed_settings` without a signature; :func:`make_planner` reads
    them with the same rule against the constructor.
    """
    parsed = _planner_spec(spec)
    return parsed.name, typed_settings(parsed, what="planner spec")


def _constructor_params(factory: Callable[..., Planner]) -> dict[str, inspect.Parameter]:
    return {n: p for n, p in inspect.signature(_class(factory)).parameters.items() if n != "self"}


def make_planner(name: str, **kwargs) -> Planner:
    """Build a planner by name or spec (see ``parse_planner_spec``); unknown names or settings
    are reported with the available ones.

    A spec's settings are read as the constructor's annotation or default says (the rule of
    :func:`deepexplore.specs.typed_settings`): a bool setting takes true/false (``7`` is
    refused, not taken as true), an int one a whole number, a float one any number; others any
    literal. Keyword arguments are passed as they are and override the spec's settings.
    """
    spec = _planner_spec(name)
    try:
        factory = PLANNERS[spec.name]
    except KeyError:
        raise ValueError(f"unknown planner {spec.name!r}; choose one of {', '.join(sorted(PLANNERS))}") from None
    params = _constructor_params(factory)
    fixed = sorted(set(spec.settings) & set(_ENTRIES[spec.name][1]))
    if fixed:  # a variant is its fixed settings: drl-dense:rarefaction=True would be drl
        raise ValueError(f"planner {spec.name!r} fixes {', '.join(fixed)}; choose the planner that has the "
                         f"setting you want (e.g. drl for a rarefied graph) instead of setting it here")
    unknown = sorted((set(spec.settings) | set(kwargs)) - set(params))
    if unknown:
        raise ValueError(f"planner {spec.name!r} has no setting {', '.join(unknown)}; "
                         f"its settings are: {', '.join(params) or '(none)'}")
    settings = typed_settings(spec, params, what="planner spec")
    settings.update(kwargs)
    return factory(**settings)
