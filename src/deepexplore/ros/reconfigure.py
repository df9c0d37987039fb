"""The planner node's runtime parameters through dynamic_reconfigure, without a catkin build.

dynamic_reconfigure's Python server takes a *config type*: a module that a catkin build
generates from a ``.cfg`` file (``config_description``, ``defaults``, ``min``, ``max``,
``level``, ``type``). Debian's ``python3-dynamic-reconfigure`` ships the server, the client and
``dynparam`` but this package is built by nobody, so :func:`config_type` builds the same object
in Python from :class:`~deepexplore.ros.params.PlannerParams`: the defaults are the values the
node started with (a launch file's), the bounds those that the parameter checks accept.

``rosrun dynamic_reconfigure dynparam set /explore planner_frequency 2.0`` (or
``rqt_reconfigure``, or ``dynamic_reconfigure.client.Client("/explore")``) then changes a
running node; a value the checks refuse is logged and the old one kept. Pure Python, no ROS
import: the node hands the object to ``dynamic_reconfigure.server.Server``.
"""

from __future__ import annotations

import math
from dataclasses import fields, replace
from types import SimpleNamespace
from typing import Any, get_type_hints

from deepexplore.ros.params import ParamError, PlannerParams

#: name -> (min, max, what changes at runtime). Node-level: read at every cycle. Engine-level:
#: the engine reads them from its config at every update (EngineConfig fields).
RUNTIME: dict[str, tuple[float | None, float | None, str]] = {
    "planner_frequency": (0.01, 100.0, "planning cycles per second (Hz)"),
    "planning_budget": (0.01, 3600.0, "s; a longer planning cycle is warned about"),
    "transform_tolerance": (0.0, 60.0, "s; the oldest pose the node plans from (0: any age)"),
    "goal_tolerance": (0.0, 100.0, "m; a goal this close to the last one sent is not re-sent"),
    "reopen_area": (0.0, 1e6, "m^2 of new map knowledge that reopens a done exploration"),
    "publish_waypoint": (None, None, "publish on ~waypoint_topic"),
    "progress_timeout": (0.0, 3600.0, "s; blacklist a goal without progress for this long (0: never)"),
    "min_frontier_size": (0.0, 100.0, "m; shorter frontier clusters do not count"),
    "blacklist_radius": (0.0, 100.0, "m; nodes and frontier cells this close to a blacklisted goal are skipped"),
    "snap_radius": (0.0, 100.0, "m; how far to look for a free cell to plan from"),
    "return_to_init": (None, None, "once done, drive back to the first pose"),
}

_KINDS = {float: "double", int: "int", bool: "bool", str: "str"}


def config_type(params: PlannerParams) -> SimpleNamespace:
    """The config type dynamic_reconfigure's ``Server`` expects, for the :data:`RUNTIME`
    parameters, with ``params``' values as defaults."""
    hints = get_type_hints(PlannerParams)
    described = []
    for f in fields(PlannerParams):
        if f.name not in RUNTIME:
            continue
        lo, hi, what = RUNTIME[f.name]
        kind = _KINDS[hints[f.name]]
        default = getattr(params, f.name)
        if kind == "bool":
            lo, hi = False, True
        described.append({"name": f.name, "type": kind, "default": default, "level": 1, "description": what,
                          "min": lo, "max": hi, "srcline": 0, "srcfile": __file__, "edit_method": "",
                          "ctype": kind, "cconsttype": f"const {kind}"})
    description = {"name": "Default", "type": "", "state": True, "cstate": "true", "id": 0, "parent": 0,
                   "parameters": described, "groups": [], "srcline": 0, "srcfile": __file__, "class": "DEFAULT",
                   "parentclass": "", "parentname": "Default", "field": "default", "upper": "DEFAULT",
                   "lower": "groups"}
    return SimpleNamespace(config_description=description,
                           defaults={p["name"]: p["default"] for p in described},
                           min={p["name"]: p["min"] for p in described},
                           max={p["name"]: p["max"] for p in described},
                           level={p["name"]: p["level"] for p in described},
                           type={p["name"]: p["type"] for p in described},
                           all_level=1)


def apply(params: PlannerParams, config: dict[str, Any]) -> PlannerParams:
    """``params`` with the :data:`RUNTIME` values of ``config`` (a dynamic_reconfigure config),
    checked as at start-up: a bad value raises :class:`ParamError`."""
    hints = get_type_hints(PlannerParams)
    changes = {}
    for name in RUNTIME:
        if name not in config:
            continue
        value = config[name]
        kind = hints[name]
        if kind is float:
            value = float(value)
            if not math.isfinite(value):
                raise ParamError(f"~{name} must be a finite number, got {config[name]!r}")
        elif kind is bool:
            value = bool(value)
        changes[name] = value
    return replace(params, **changes)
