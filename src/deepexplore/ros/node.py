"""What both nodes share: the entry point (``--help``, init, parameters, spin)."""

from __future__ import annotations

import inspect
import sys
from collections.abc import Callable, Sequence
from dataclasses import fields

from deepexplore.ros import import_rospy
from deepexplore.ros.params import ParamError


def params_help(cls) -> str:
    """The parameters, their defaults and notes (the ``--help`` text)."""
    src = inspect.getsource(cls).splitlines()
    notes = {}
    for line in src:
        s = line.strip()
        if ":" in s and "#" in s and not s.startswith(("#", '"')):
            notes[s.split(":", 1)[0]] = s.split("#", 1)[1].strip()
    rows = [f"  ~{f.name} (default {f.default!r}){': ' + notes[f.name] if f.name in notes else ''}"
            for f in fields(cls)]
    return "\n".join(rows)


def run_node(name: str, params_cls, make_node: Callable, argv: Sequence[str] | None = None, doc: str = "") -> int:
    """Shared entry point: ``--help``; init the node; read and check its private parameters;
    build and spin it. Returns the exit status (2 for bad parameters)."""
    argv = list(sys.argv if argv is None else argv)
    if any(a in ("-h", "--help") for a in argv[1:]):
        print(f"{doc}\nparameters (set as _name:=value, or <param> in a launch file):\n{params_help(params_cls)}")
        return 0
    rospy = import_rospy()
    rospy.init_node(name, argv=argv)
    ns = rospy.get_name() + "/"
    given = [n[len(ns):] for n in rospy.get_param_names() if n.startswith(ns)]
    for bad in params_cls.unknown(given):
        rospy.logwarn("~%s is not a parameter of this node (ignored); its parameters: %s", bad,
                      ", ".join(params_cls.names()))
    try:
        params = params_cls.read(lambda n, d: rospy.get_param("~" + n, d))
        node = make_node(rospy, params)
    except (ParamError, ValueError) as exc:
        rospy.logfatal("%s", exc)
        print(f"error: {exc}", file=sys.stderr)
        return 2
    node.spin()
    return 0
