"""The engine's settings and its answer: :class:`EngineConfig` (checked when it is made),
:class:`Plan` (one decision), the planners a robot cannot run (:data:`PRIVILEGED_PLANNERS`),
and the small readers of the caller's inputs (poses, stamps) that the engine and the CLI share.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from deepexplore.config import PROFILES, SimConfig
from deepexplore.maps.loaders import MAX_RESOLUTION
from deepexplore.planners import parse_planner_spec, planners_with
from deepexplore.specs import parse_point

#: Planners that read the ground truth (their class says ``privileged = True``): a robot has
#: none, so the engine refuses them.
PRIVILEGED_PLANNERS = planners_with("privileged")
STATUSES = ("exploring", "done", "stuck")


def privileged(specs: Sequence[str]) -> list[str]:
    """The planner specs among ``specs`` whose planner reads the ground truth (the engine refuses them)."""
    return [p for p in specs if parse_planner_spec(p)[0] in PRIVILEGED_PLANNERS]


#: The largest robot radius (metres) the engine takes: a wider disc is a unit slip (millimetres
#: given as metres), and its inflation kernel alone would not fit in memory.
MAX_ROBOT_RADIUS = 10.0
#: The finest planning cell (metres) the engine takes when it is given (``planning_cell``).
MIN_PLANNING_CELL = 0.01


def _number(value) -> bool:
    """A real number, not a bool (True is an int) nor a string."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


@dataclass(frozen=True)
class EngineConfig:
    """The engine's parameters (lengths in metres, times in seconds).

    - ``planner``: a planner spec for :func:`deepexplore.planners.make_planner`: ``nearest``,
      ``utility``, ``hierarchical``, ``drl`` (or ``drl-dense``), with ``NAME:KEY=VALUE``
      settings. ``oracle`` and ``rollout`` read the ground truth and are refused.
    - ``profile``: the :data:`deepexplore.config.PROFILES` entry whose grid the engine plans on
      (``large``: 0.4 m cells, 20 m sensor, 2 m node lattice). The ``small`` profile counts in
      cells of any size and plans at the first grid's own resolution.
    - ``robot_radius``: the robot as a disc (at most ``MAX_ROBOT_RADIUS``, 10 m); free cells a
      robot centred there would overlap an obstacle from are blocked
      (:func:`~deepexplore.sensing.occupancy.inflation_kernel`: up to half a planning cell needs
      no inflation).
    - ``min_frontier_size``: frontier clusters (8-connected frontier cells, one cell counting
      as a planning cell's side) shorter than this do not keep the exploration going
      (explore_lite's ``min_frontier_size``). The default 0 counts every frontier cell: the
      frontier rule already ignores single unknown cells, and at 0.4 m one cell is what a room
      glimpsed through a door or a lidar shadow behind a pillar often leaves (explore_lite's
      0.5 m, meant for 0.05 m costmaps, stopped the TurtleBot3 sandbox at 92 %).
    - ``free_fraction``: a planning cell is free only if at least this fraction of its area
      is known free in the robot's grid (and none of it occupied); however small, a cell with
      no known-free area is never free.
    - ``snap_radius``: how far the engine looks for a free cell to plan from when the robot's
      own cell is not free.
    - ``progress_timeout``: a goal whose path length from the robot did not shrink (by
      ``PROGRESS_M``) for this long is blacklisted (explore_lite's ``progress_timeout``;
      path length, not straight-line distance, so that a detour around a rack is progress),
      and so is a goal the robot has stood at for ``ARRIVED_S`` (10 s, twice gmapping's map
      interval) that is still chosen, or that it reached and left that long ago and is still
      a frontier (its scans from there do not clear it); None never
      blacklists. Each goal chosen in the last ``TRACK_DECISIONS`` decisions keeps its own
      record, so a planner that alternates between goals does not restart the timeout.
      Time is the ``stamp`` passed to ``update`` (else the monotonic clock).
    - ``blacklist_radius``: nodes and frontier cells this close to a blacklisted goal are
      skipped from then on.
    - ``return_to_start``: once done, the waypoint is the first pose the engine saw
      (explore_lite's ``return_to_init``) until the robot is back.
    - ``planning_cell``: the planning grid's cell in metres; None (the default) chooses it
      from the first grid's resolution and ``robot_radius``
      (:func:`deepexplore.config.planning_cell`: 0.1 m for a 0.2 m robot on a 0.05 m map,
      where 0.4 m cells would close doors); given, from ``MIN_PLANNING_CELL`` (0.01 m) to
      ``MAX_RESOLUTION`` (2 m). A planning grid of more than ``MAX_PLANNING_CELLS`` cells, or
      an inflation wider than ``MAX_INFLATION_CELLS`` grid cells, is refused by ``update``
      with a GridError before it is allocated. The profile's lengths stay in metres
      (:meth:`~deepexplore.config.SimConfig.at_cell`).

    The engine does not loop: call ``update`` at your planning rate (explore_lite's
    ``planner_frequency``; about 1 Hz suits a robot at 0.5 m/s).
    """

    planner: str = "nearest"
    profile: str = "large"
    robot_radius: float = 0.2
    min_frontier_size: float = 0.0
    free_fraction: float = 0.5
    snap_radius: float = 1.0
    progress_timeout: float | None = 30.0
    blacklist_radius: float = 1.0
    return_to_start: bool = False
    planning_cell: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.planner, str):
            raise ValueError(f"planner must be a planner spec (a string such as 'nearest'), got {self.planner!r}")
        if not isinstance(self.profile, str) or self.profile not in PROFILES:
            raise ValueError(f"unknown profile {self.profile!r}; choose one of {', '.join(sorted(PROFILES))}")
        name, _ = parse_planner_spec(self.planner)
        if name in PRIVILEGED_PLANNERS:
            raise ValueError(f"planner {name!r} reads the ground-truth map, which a robot does not have; "
                             f"choose nearest, utility, hierarchical or drl")
        if not isinstance(self.return_to_start, (bool, np.bool_)):  # 'no' is a truthy string
            raise ValueError(f"return_to_start must be true or false, got {self.return_to_start!r}")
        for key in ("robot_radius", "min_frontier_size", "snap_radius", "blacklist_radius"):
            value = getattr(self, key)
            if not (_number(value) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{key} must be a finite number >= 0 (metres), got {value!r}")
        if self.robot_radius > MAX_ROBOT_RADIUS:
            raise ValueError(f"robot_radius must be at most MAX_ROBOT_RADIUS = {MAX_ROBOT_RADIUS:g} m, got "
                             f"{self.robot_radius!r} (millimetres given as metres? 200 mm is 0.2)")
        f = self.free_fraction
        if not (_number(f) and 0.0 < f <= 1.0):
            raise ValueError(f"free_fraction must be a number in (0, 1], got {f!r}")
        c = self.planning_cell
        if c is not None and not (_number(c) and math.isfinite(c) and MIN_PLANNING_CELL <= c <= MAX_RESOLUTION):
            raise ValueError(f"planning_cell must be a finite length > 0 metres, from MIN_PLANNING_CELL = "
                             f"{MIN_PLANNING_CELL:g} m to MAX_RESOLUTION = {MAX_RESOLUTION:g} m (or None: chosen "
                             f"from the map), got {c!r}")
        t = self.progress_timeout
        if t is not None and not (_number(t) and t > 0):
            raise ValueError(f"progress_timeout must be > 0 seconds (or None: never blacklist), got {t!r}")

    @property
    def sim_config(self) -> SimConfig:
        """The profile with this robot's radius and planning cell (before any grid is seen)."""
        return PROFILES[self.profile].with_(robot_radius=float(self.robot_radius), planning_cell=self.planning_cell)


@dataclass
class Plan:
    """One decision of the engine.

    ``waypoint``: where to drive next, (x, y) metres in the grid's frame, or None; for the
    graph planners the next graph node on the way (``drl``: its chosen node, which may be far),
    for the fallback the frontier cell itself. ``goal``: the frontier goal the waypoint leads
    to; ``path``: points from the robot to the goal (graph nodes, or grid cells every node
    spacing). ``status``: ``exploring``, ``done`` (no reachable frontier left for the robot's
    disc; with ``return_to_start`` the waypoint is the start) or ``stuck`` (``reason`` says
    why). ``source``: ``planner``, ``rescue`` (the planner found nothing; anchors laid to the
    nearest reachable frontier, the robot heads for it), ``fallback`` (grid search) or ``return``. ``graph_update``:
    what step 3 did (``init``, ``unchanged``, ``incremental``, ``rebuild: flip``,
    ``rebuild: growth``, ``rebuild: relocate``). ``frontiers``: reachable frontier cells that
    count for done. Times in seconds: resampling, graph update, decision and the whole call.
    """

    status: str
    reason: str
    waypoint: tuple[float, float] | None = None
    goal: tuple[float, float] | None = None
    path: list[tuple[float, float]] = field(default_factory=list)
    source: str = ""
    graph_update: str = ""
    frontiers: int = 0
    resample_s: float = 0.0
    update_s: float = 0.0
    decide_s: float = 0.0
    total_s: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        """A few lines for people: status, waypoint, goal, reason, timing."""
        def xy(p):
            return "none" if p is None else f"{p[0]:.2f}, {p[1]:.2f}"
        return "\n".join([f"status        {self.status}", f"waypoint      {xy(self.waypoint)}",
                          f"goal          {xy(self.goal)}", f"reason        {self.reason}",
                          f"planning ms   {1e3 * self.total_s:.1f} (resample {1e3 * self.resample_s:.1f}, graph "
                          f"{1e3 * self.update_s:.1f}, decision {1e3 * self.decide_s:.1f})"])


def parse_pose(text: str) -> tuple[float, ...]:
    """``"X,Y[,YAW]"`` (metres, radians) -> a pose tuple; a ValueError names the form."""
    values = parse_point(text, float, (2, 3))
    if values is None:
        raise ValueError(f"pose {text!r} is not X,Y or X,Y,YAW (metres in the map frame, yaw in radians), "
                         f"e.g. --pose 1.5,-2.0")
    return values


def _stamp_seconds(stamp) -> float | None:
    """``stamp`` as seconds, or None when it is no finite number (the engine then says stuck:
    bad inputs give a plan, not an exception, and a NaN time would stop the progress timeout)."""
    if isinstance(stamp, bool):
        return None
    try:
        value = float(stamp)
    except (TypeError, ValueError, OverflowError):
        return None
    return value if math.isfinite(value) else None


def _pose_xy(pose: Sequence[float]) -> tuple[float, float] | None:
    values = [float(v) for v in pose]
    if len(values) not in (2, 3):
        raise ValueError(f"pose must be (x, y) or (x, y, yaw) in metres, got {pose!r}")
    if not all(math.isfinite(v) for v in values[:2]):
        return None
    return values[0], values[1]
