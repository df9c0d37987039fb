"""The nodes' ROS parameters: one dataclass per node, read and checked without ROS.

``PlannerParams.read(get)`` / ``BridgeParams.read(get)`` take ``get(name, default)`` (the node
passes ``lambda n, d: rospy.get_param("~" + n, d)``), type every value by its field (a bool
also from ``"true"`` / ``"false"``, a float also from an int) and check it; a bad value raises
:class:`ParamError` naming ``~name``, what it got and what to set instead. The field docs are
the parameter tables of docs/robot.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, fields
from typing import Any, TypeVar, get_type_hints

from deepexplore.config import PROFILES
from deepexplore.online.engine import PRIVILEGED_PLANNERS, EngineConfig
from deepexplore.planners import PLANNERS, parse_planner_spec
from deepexplore.specs import parse_point, typed_value

Getter = Callable[[str, Any], Any]
T = TypeVar("T", bound="_Params")



def robot_planners() -> list[str]:
    """The planners a robot can run (``NAME[:KEY=VALUE,...]``): every registered planner but the
    privileged ones, as the engine decides."""
    return sorted(n for n in PLANNERS if n not in PRIVILEGED_PLANNERS)


class ParamError(ValueError):
    """A ROS parameter that cannot be used; the message names ``~param`` and the fix."""


_MUST_BE = {bool: "true or false", int: "a whole number", float: "a number"}


def _coerce(name: str, kind: Any, value: Any) -> Any:
    """``value`` typed as field ``name``'s ``kind`` by the specs' one rule (``typed_value``),
    numbers as floats where the field is one and finite (a rate or a length of inf is no
    setting)."""
    if kind is str:
        if not isinstance(value, str):
            raise ParamError(f"~{name} must be a string, got {value!r}")
        return value.strip()
    out = typed_value(value, kind)
    if out is None:
        raise ParamError(f"~{name} must be {_MUST_BE[kind]}, got {value!r}")
    if kind is float:
        out = float(out)
        if not math.isfinite(out):
            raise ParamError(f"~{name} must be a finite number, got {value!r}")
    return out


class _Params:
    @classmethod
    def read(cls: type[T], get: Getter) -> T:
        """The parameters from ``get(name, default)``, typed and checked (ParamError)."""
        hints = get_type_hints(cls)
        values = {f.name: _coerce(f.name, hints[f.name], get(f.name, f.default)) for f in fields(cls)}
        return cls(**values)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def unknown(cls, given: Iterable[str]) -> list[str]:
        """The names in ``given`` (private parameter names, without ``~``) that are no parameter
        of this node: a typo in a launch file is otherwise silently ignored."""
        known = set(cls.names())
        return sorted(n for n in given if n not in known)


def _positive(name: str, value: float, unit: str) -> None:
    if not value > 0:
        raise ParamError(f"~{name} must be > 0 {unit}, got {value!r}")


def _non_negative(name: str, value: float, unit: str) -> None:
    if not value >= 0:
        raise ParamError(f"~{name} must be >= 0 {unit}, got {value!r}")


def _frame(name: str, value: str) -> None:
    if not value or value.startswith("/") or " " in value:
        raise ParamError(f"~{name} must be a TF frame name without a leading '/' (e.g. map, base_link), "
                         f"got {value!r}")


@dataclass(frozen=True)
class PlannerParams(_Params):
    """``deepexplore_planner``'s parameters (docs/robot.md, "Parameters of the node")."""

    planner: str = "nearest"            # nearest | utility | hierarchical | drl [:KEY=VALUE,...]
    profile: str = "large"              # the planning grid: large (metric) | small (the map's cells)
    robot_radius: float = 0.2           # m; the engine inflates obstacles by it
    planning_cell: float = 0.0          # m; 0 = chosen from the map and robot_radius (0.1 on a 0.05 m map)
    min_frontier_size: float = 0.0      # m (explore_lite: 0.5, which leaves rooms at 0.4 m cells)
    progress_timeout: float = 30.0      # s; 0: never blacklist a goal (explore_lite)
    return_to_init: bool = False        # drive back to the first pose when done (explore_lite)
    planner_frequency: float = 1.0      # Hz (explore_lite)
    visualize: bool = False             # publish ~frontiers and ~graph (explore_lite)
    global_frame: str = "map"           # the map's frame when its header has none
    robot_base_frame: str = "base_link"  # explore_lite
    transform_tolerance: float = 0.3    # s to wait for map -> base_link (explore_lite)
    pose_source: str = "tf"             # tf | odom
    odom_topic: str = "/state_estimation"  # nav_msgs/Odometry in the map frame (TARE / ARiADNE-ROS)
    costmap_topic: str = "/map"         # nav_msgs/OccupancyGrid (explore_lite's name; give the SLAM map)
    costmap_updates_topic: str = ""     # map_msgs/OccupancyGridUpdate; "" = costmap_topic + "_updates"
    waypoint_topic: str = "/way_point"  # geometry_msgs/PointStamped (TARE / ARiADNE-ROS)
    publish_waypoint: bool = True       # publish on waypoint_topic
    use_move_base: bool = False         # send the frontier goal to move_base (actionlib)
    move_base_action: str = "move_base"  # the action's namespace
    goal_tolerance: float = 0.4         # m; a goal this close to the last one sent is not re-sent
    start_paused: bool = False          # wait for ~resume before the first waypoint
    snap_radius: float = 1.0            # m; engine: look this far for a free cell to plan from
    free_fraction: float = 0.5          # engine: a planning cell is free if this share is known free
    blacklist_radius: float = 1.0       # m; engine
    free_thresh: float = 0.196          # map values <= 100 * this are free (map_server)
    occupied_thresh: float = 0.65       # map values >= 100 * this are occupied (map_server)
    map_type: str = "occupancy"         # occupancy (a SLAM map) | costmap (costmap_2d values: >= costmap_lethal blocks)
    costmap_lethal: int = 99            # with map_type costmap: the lowest blocking cost (99 inscribed, 100 lethal)
    reopen_area: float = 1.0            # m^2 of new map knowledge after done that lets the engine reopen it
    planning_budget: float = 2.0        # s; a planning cycle that runs longer is warned about (and shown in ~status)

    def __post_init__(self) -> None:
        try:
            name, _ = parse_planner_spec(self.planner) if self.planner else ("", {})
        except ValueError as exc:
            raise ParamError(f"~planner {self.planner!r}: {exc}") from None
        if name in PRIVILEGED_PLANNERS:
            raise ParamError(f"~planner {self.planner!r} reads the ground-truth map, which a robot does not have; "
                             f"set ~planner to one of {', '.join(robot_planners())}")
        if name not in PLANNERS:
            raise ParamError(f"~planner {self.planner!r} is not a planner; set it to one of "
                             f"{', '.join(robot_planners())} (settings as NAME:KEY=VALUE,...)")
        if self.profile not in PROFILES:
            raise ParamError(f"~profile {self.profile!r} is unknown; set it to one of {', '.join(sorted(PROFILES))}")
        _positive("planner_frequency", self.planner_frequency, "Hz")
        _non_negative("progress_timeout", self.progress_timeout, "seconds (0: never blacklist)")
        _non_negative("transform_tolerance", self.transform_tolerance, "seconds")
        _non_negative("goal_tolerance", self.goal_tolerance, "metres")
        _non_negative("reopen_area", self.reopen_area, "square metres")
        _positive("planning_budget", self.planning_budget, "seconds")
        for key in ("robot_radius", "min_frontier_size", "snap_radius", "blacklist_radius"):
            _non_negative(key, getattr(self, key), "metres")
        _non_negative("planning_cell", self.planning_cell, "metres (0: chosen from the map)")
        if not 0.0 < self.free_fraction <= 1.0:
            raise ParamError(f"~free_fraction must be in (0, 1], got {self.free_fraction!r}")
        if not 0.0 <= self.free_thresh < self.occupied_thresh <= 1.0:
            raise ParamError(f"need 0 <= ~free_thresh ({self.free_thresh:g}) < ~occupied_thresh "
                             f"({self.occupied_thresh:g}) <= 1")
        if self.map_type not in ("occupancy", "costmap"):
            raise ParamError(f"~map_type must be occupancy (a SLAM map: ~free_thresh / ~occupied_thresh) or costmap "
                             f"(costmap_2d's 0-100: >= ~costmap_lethal blocks), got {self.map_type!r}")
        if not 1 <= self.costmap_lethal <= 100:
            raise ParamError(f"~costmap_lethal must be a cost in 1..100 (99: inscribed and lethal block, 100: lethal "
                             f"only), got {self.costmap_lethal}")
        if self.pose_source not in ("tf", "odom"):
            raise ParamError(f"~pose_source must be tf (look up global_frame -> robot_base_frame) or odom "
                             f"(read ~odom_topic), got {self.pose_source!r}")
        _frame("global_frame", self.global_frame)
        _frame("robot_base_frame", self.robot_base_frame)
        for key in ("costmap_topic", "waypoint_topic", "odom_topic", "move_base_action"):
            if not getattr(self, key):
                raise ParamError(f"~{key} must name a topic (or action), got an empty string")

    @property
    def updates_topic(self) -> str:
        return self.costmap_updates_topic or self.costmap_topic + "_updates"

    @property
    def map_thresholds(self) -> tuple[float, float]:
        """(free_thresh, occupied_thresh) the map is read with. A costmap's values are costs, not
        probabilities: below ``costmap_lethal`` free (1-98 are costs of free space, which the
        SLAM thresholds would read as unknown: false frontiers all along the inflation), from it
        on blocked."""
        if self.map_type == "costmap":
            return (self.costmap_lethal - 1) / 100.0, self.costmap_lethal / 100.0
        return self.free_thresh, self.occupied_thresh

    def engine_config(self) -> EngineConfig:
        """The :class:`EngineConfig` these parameters describe. On a costmap the engine inflates
        nothing (robot radius 0): the costmap's inscribed cells already keep the robot's centre
        off every obstacle, and growing them by the radius again would close what move_base
        drives through; the planning cell stays what the radius chooses (half of it, unless
        ``planning_cell`` is set)."""
        radius, cell = self.robot_radius, self.planning_cell or None
        if self.map_type == "costmap":
            cell = cell or (self.robot_radius / 2.0 if self.robot_radius > 0 else None)
            radius = 0.0
        return EngineConfig(planner=self.planner, profile=self.profile, robot_radius=radius,
                            planning_cell=cell, min_frontier_size=self.min_frontier_size,
                            free_fraction=self.free_fraction,
                            snap_radius=self.snap_radius,
                            progress_timeout=self.progress_timeout if self.progress_timeout > 0 else None,
                            blacklist_radius=self.blacklist_radius, return_to_start=self.return_to_init)


@dataclass(frozen=True)
class BridgeParams(_Params):
    """``deepexplore_sim_bridge``'s parameters (docs/robot.md, "The simulator bridge")."""

    map: str = "office:2:width_m=24,height_m=16,corridors_x=2,corridors_y=1"  # a map spec or a ROS YAML
    start: str = ""                     # "X,Y" metres in the map frame; "" = the map's start
    resolution: float = 0.0             # m per published cell, dividing the map's; 0 = the map's cell / N nearest 0.05
    pad: str = "0,0"                    # "ROWS,COLS" wall cells (published) added above / left of the map
    profile: str = "large"              # speed and sensor range defaults
    speed: float = 0.0                  # m/s; 0 = the profile's robot_speed (large: 2 m/s)
    sensor_range: float = 0.0           # m; 0 = the profile's (large: 20 m)
    num_rays: int = 1440
    scan_spacing: float = 0.2           # m driven between two scans (a 10 Hz lidar at 2 m/s)
    goal_tolerance: float = 0.4         # m; a waypoint on unknown cells is reached at a known free cell this close
    robot_radius: float = 0.2           # m; ~status's explored share counts what a disc of this radius covers
    rate: float = 20.0                  # Hz of the motion, TF and odometry
    map_rate: float = 2.0               # Hz of /map (and /map_updates)
    grow: bool = False                  # publish only the known part (in chunk steps), so the map grows
    chunk: float = 1.0                  # m; growth step
    flip_fraction: float = 0.0          # share of known cells flipped free <-> occupied in each map (SLAM noise)
    publish_updates: bool = False       # publish map_msgs/OccupancyGridUpdate between full maps
    full_map_period: float = 5.0        # s between full maps while publish_updates (and on growth)
    global_frame: str = "map"
    odom_frame: str = "odom"
    robot_base_frame: str = "base_link"
    map_topic: str = "/map"
    odom_topic: str = "/state_estimation"
    waypoint_topic: str = "/way_point"
    move_base_server: bool = False      # also serve a move_base action (MoveBaseAction) on move_base
    seed: int = 0

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ParamError(f"~profile {self.profile!r} is unknown; set it to one of {', '.join(sorted(PROFILES))}")
        _non_negative("resolution", self.resolution, "metres (0: the map's cell / N nearest to 0.05 m)")
        for key, unit in (("rate", "Hz"), ("map_rate", "Hz"), ("chunk", "metres"),
                          ("scan_spacing", "metres"), ("full_map_period", "seconds")):
            _positive(key, getattr(self, key), unit)
        for key in ("speed", "sensor_range"):
            _non_negative(key, getattr(self, key), "(0: the default)")
        for key in ("goal_tolerance", "robot_radius"):
            _non_negative(key, getattr(self, key), "metres")
        if self.num_rays < 8:
            raise ParamError(f"~num_rays must be >= 8, got {self.num_rays}")
        if not 0.0 <= self.flip_fraction < 0.5:
            raise ParamError(f"~flip_fraction must be in [0, 0.5), got {self.flip_fraction!r}")
        self.start_xy()
        self.pad_cells()
        for key in ("global_frame", "odom_frame", "robot_base_frame"):
            _frame(key, getattr(self, key))
        if not self.map:
            raise ParamError("~map must be a map spec (e.g. office:2, generated:7) or a ROS map YAML")

    def start_xy(self) -> tuple[float, float] | None:
        if not self.start:
            return None
        point = parse_point(self.start, float)
        if point is None:
            raise ParamError(f"~start must be X,Y in metres in the map frame, finite (e.g. -1.0,0.5), "
                             f"got {self.start!r}")
        return point

    def pad_cells(self) -> tuple[int, int]:
        point = parse_point(self.pad, int)
        if point is None:
            raise ParamError(f"~pad must be ROWS,COLS (whole cells >= 0, e.g. 5,3), got {self.pad!r}")
        r, c = point
        if r < 0 or c < 0:
            raise ParamError(f"~pad must be >= 0 cells, got {self.pad!r}")
        return r, c

    @property
    def speed_mps(self) -> float:
        return self.speed or float(PROFILES[self.profile].robot_speed)

    @property
    def sensor_range_m(self) -> float:
        cfg = PROFILES[self.profile]
        return self.sensor_range or float(cfg.sensor_range * cfg.resolution)
