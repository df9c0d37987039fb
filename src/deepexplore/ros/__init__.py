"""ROS 1 nodes over the planning engine: ``planner_node`` (the robot's map in, ``/way_point`` or
move_base goals out) and ``sim_bridge`` (the project's simulator as a fake robot); docs/robot.md.

Nothing here imports ROS at import time: ``import deepexplore`` and the pure helpers
(:mod:`~deepexplore.ros.convert`, :mod:`~deepexplore.ros.params`, :mod:`~deepexplore.ros.simdrive`)
work without it. The nodes call :func:`import_rospy` first.

**How the nodes find rospy.** Debian's ROS 1 (``apt-get install ros-base python3-rospy ...``)
installs its Python packages into the *system* interpreter's ``/usr/lib/python3/dist-packages``,
which a virtual environment does not see. :func:`import_rospy` tries a plain ``import rospy``
first (a ROS environment on ``PYTHONPATH``, e.g. ``source /opt/ros/noetic/setup.bash``, wins);
if that fails it *appends* the directories of ``DEEPEXPLORE_ROS_PYTHONPATH`` (``:``-separated),
else ``/usr/lib/python3/dist-packages`` and ``/opt/ros/*/lib/python3/dist-packages``, to
``sys.path`` and tries again. Appended, not prepended: the venv's numpy, yaml and the rest keep
precedence, and only what the venv lacks (rospy, genpy, the message packages, tf2) comes from
the system. The system interpreter must be the venv's minor version (Debian bookworm: 3.11),
since tf2's bindings are compiled for it.
"""

from __future__ import annotations

import glob
import importlib
import os
import sys

#: What a ROS 1 install must provide for the nodes (Debian bookworm package names).
APT_PACKAGES = ("ros-base", "python3-rospy", "python3-nav-msgs", "python3-geometry-msgs", "python3-tf2-ros",
                "python3-move-base-msgs", "python3-actionlib", "python3-visualization-msgs", "python3-map-msgs",
                "python3-std-srvs", "python3-dynamic-reconfigure", "rosbash")


class RosUnavailable(ImportError):
    """rospy (or a message package) cannot be imported; the message says what to install."""


def ros_python_dirs() -> list[str]:
    """Where :func:`import_rospy` looks for ROS's Python packages, in order."""
    env = os.environ.get("DEEPEXPLORE_ROS_PYTHONPATH")
    if env:
        return [d for d in env.split(os.pathsep) if d]
    return ["/usr/lib/python3/dist-packages", *sorted(glob.glob("/opt/ros/*/lib/python3/dist-packages"))]


def import_rospy():
    """Import and return ``rospy``, extending ``sys.path`` (appending) if needed; see the module
    docstring. Raises :class:`RosUnavailable` naming the packages to install."""
    try:
        return importlib.import_module("rospy")
    except ImportError:
        pass
    added = [d for d in ros_python_dirs() if os.path.isdir(d) and d not in sys.path]
    sys.path.extend(added)
    try:
        return importlib.import_module("rospy")
    except ImportError as exc:
        for d in added:  # leave sys.path as it was
            sys.path.remove(d)
        raise RosUnavailable(
            f"cannot import rospy ({exc}); looked in {ros_python_dirs()} after the interpreter's own path. "
            f"Install ROS 1 (Debian: apt-get install {' '.join(APT_PACKAGES)}), or set "
            f"DEEPEXPLORE_ROS_PYTHONPATH to the directory holding rospy") from exc


def import_ros_module(name: str):
    """Import a ROS Python module (``nav_msgs.msg``, ``tf2_ros``, ...) after :func:`import_rospy`,
    with an error that names the Debian package when it is missing."""
    import_rospy()
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        pkg = "python3-" + name.split(".")[0].replace("_", "-")
        raise RosUnavailable(f"cannot import {name} ({exc}); install it: apt-get install {pkg}") from exc
