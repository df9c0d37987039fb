"""The belief-only planning engine: the robot's occupancy grid and pose in, the next waypoint out.

:class:`ExplorationEngine` is what a robot runs (the ROS node is a thin shell over it). Each
:meth:`~ExplorationEngine.update` takes the robot's own SLAM grid (ROS OccupancyGrid
semantics, any resolution; :mod:`deepexplore.sensing.occupancy`) and its pose in metres, and

1. **resamples** the grid (its float32 resolution read as the decimal it was sent as, see
   :meth:`~ExplorationEngine._exact`) conservatively onto the profile's planning grid (a wall never
   opens; the planning cell chosen from the grid's resolution and ``robot_radius``) and blocks
   the planning cells that hold no place where a disc of ``robot_radius`` fits, judged on the
   grid's own cells (:func:`~deepexplore.sensing.occupancy.planning_belief`); the result is
   the planning belief;
2. **snaps** the robot to the nearest free planning cell within ``snap_radius`` (it may sit
   in an inflated obstacle, or on cells SLAM has not marked yet), or reports ``stuck``;
3. **brings the frontiers and the informative graph up to date**: incrementally in the box
   of changed cells when every change is one the graph's incremental update is exact for
   (unknown or occupied cells becoming known or free), otherwise by a rebuild: when a free
   cell stops being free (SLAM flipped it, or a new wall's inflation covers it), when the
   grid grows past the planning frame (origin or size change), or when the robot has no
   node in sight. A rebuild keeps the visited-node guidepost (visited positions are kept in
   metres and re-marked) and the goal blacklist, and resets the planner's own memory (its
   node indices belong to the old graph);
4. **decides**: ``done`` when no frontier (of at least ``min_frontier_size``, not
   blacklisted) is reachable from the robot on the planning grid (4-connected free cells,
   i.e. for a disc of ``robot_radius``); otherwise the planner's waypoint on the graph or,
   where the planner sees nothing it can reach on the graph, the simulator's rescue (anchor
   nodes along the grid path to the nearest reachable frontier, and the planner asked again),
   and only where the graph cannot route there even so, the nearest reachable frontier by a
   grid search (``source="fallback"``). Before deciding, nodes the robot reaches on the grid but
   not on the graph are joined to it through their gap (a door off the lattice), as in the
   simulator (:func:`deepexplore.graph.anchors.connect_reachable`). A goal the robot made no progress towards for
   ``progress_timeout`` seconds is blacklisted (explore_lite's rule) and the engine decides
   again at once; so is a goal the robot reached that is still a frontier ``ARRIVED_S`` later,
   chosen again or not (its scans from there could not clear it). Where only frontier cells
   near blacklisted goals are left and the last goal was blacklisted while the robot stood
   still through its whole timeout, the plan is ``stuck`` (the robot made no progress towards
   any goal), not ``done``.

Planners see a :class:`BeliefState`: the belief, frontiers, graph and robot node, and nothing
of the ground truth; the privileged planners (oracle, rollout) are refused.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from deepexplore.config import PROFILES, SimConfig
from deepexplore.graph.anchors import anchor_path, connect_reachable
from deepexplore.graph.informative import InformativeGraph
from deepexplore.maps.loaders import MAX_RESOLUTION
from deepexplore.planners import make_planner, parse_planner_spec, planners_with
from deepexplore.planners.base import Planner
from deepexplore.sensing.belief import FREE, UNKNOWN
from deepexplore.sensing.frontiers import FrontierMap
from deepexplore.sensing.occupancy import (
    GridError,
    OccupancyGrid,
    PlanningFrame,
    frame_covering,
    planning_belief,
)
from deepexplore.sensing.raycast import segment_clear
from deepexplore.sensing.reach import edge_cells, grid_path, grid_reach, nearest_target
from deepexplore.sim.explorer import Explorer, lattice_spacing
from deepexplore.sim.stepper import decide
from deepexplore.specs import parse_point

#: Planners that read the ground truth (their class says ``privileged = True``): a robot has
#: none, so the engine refuses them.
PRIVILEGED_PLANNERS = planners_with("privileged")
STATUSES = ("exploring", "done", "stuck")


def privileged(specs: Sequence[str]) -> list[str]:
    """The planner specs among ``specs`` whose planner reads the ground truth (the engine refuses them)."""
    return [p for p in specs if parse_planner_spec(p)[0] in PRIVILEGED_PLANNERS]


#: How much closer (metres) the robot must get to its goal to count as progress (SLAM poses jitter).
PROGRESS_M = 0.1
#: Seconds a robot may stand at its goal (within one planning cell) while it stays a goal: its
#: scans from there did not clear the frontier, so waiting out progress_timeout gains nothing.
#: Twice gmapping's map_update_interval (5 s), so that a map with the last scans in it can come.
ARRIVED_S = 10.0
#: Decisions a goal's progress record outlives its last choice by. A planner that alternates
#: between goals (the nearest frontier seen from the robot's node flips as the robot passes the
#: midpoint between two nodes) re-chooses each every other decision; with one record per goal
#: that flip would restart the timeout at every decision and the robot would drive between them
#: for ever. Three keeps such records alive and lets a goal left for good be forgotten.
TRACK_DECISIONS = 3
_EIGHT = np.ones((3, 3), dtype=bool)
#: The largest robot radius (metres) the engine takes: a wider disc is a unit slip (millimetres
#: given as metres), and its inflation kernel alone would not fit in memory.
MAX_ROBOT_RADIUS = 10.0
#: The finest planning cell (metres) the engine takes when it is given (``planning_cell``).
MIN_PLANNING_CELL = 0.01
#: The most cells a planning grid may have (a 700 m x 700 m floor at 0.1 m cells); checked from
#: the grid's extent before the planning belief is allocated.
MAX_PLANNING_CELLS = 50_000_000
#: The widest inflation, in the grid's own cells (robot_radius / resolution): its kernel and the
#: per-cell disc test grow with it (500 cells: a 10 m robot on a 2 cm grid).
MAX_INFLATION_CELLS = 500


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


class BeliefState:
    """What a planner reads, built from the robot's belief alone (no map, no ground truth).

    The fields planners use of the simulator (``graph``, ``current``, ``position``, ``belief``,
    ``frontiers``, ``config``, ``far_waypoints``, ``known_reachable``, ``at_node``) and its
    methods, which are :class:`~deepexplore.sim.explorer.Explorer`'s own functions (shared,
    not copied: they read nothing but these fields). ``far_waypoints`` is True: the robot's
    navigation stack drives to any reachable node.
    """

    far_waypoints = True

    @property
    def ground_truth(self):
        # AttributeError, so that hasattr() reads "no such door", with a message for whoever tries.
        raise AttributeError("a robot's belief state has no ground truth: only the simulator's Explorer "
                             "has one, for privileged planners (oracle, rollout); plan with a belief-only planner")

    frontier_candidates = Explorer.frontier_candidates
    neighbour_nodes = Explorer.neighbour_nodes
    observation = Explorer.observation
    exhausted = Explorer.exhausted
    known_free = Explorer.known_free

    def __init__(self, config: SimConfig, belief: np.ndarray, frontiers: FrontierMap,
                 graph: InformativeGraph) -> None:
        self.config = config
        self.belief = belief
        self.frontiers = frontiers
        self.graph = graph
        self.current = 0
        self.position = (0, 0)
        self.at_node = True
        self.known_reachable = 0

    @property
    def shape(self) -> tuple[int, int]:
        return self.belief.shape  # type: ignore[return-value]

    @property
    def cell_size_m(self) -> float:
        return float(self.config.resolution)


class _Graph(InformativeGraph):
    """The informative graph with one call's shortest paths kept: the planner and the engine's
    path both ask for them from the robot's node, and edges change only in ``update``.
    The arrays returned are shared; callers read them."""

    _paths: tuple[int, np.ndarray, np.ndarray] | None = None

    def update(self, belief: np.ndarray, box) -> np.ndarray:
        self._paths = None
        return super().update(belief, box)

    def add_anchors(self, belief: np.ndarray, cells: np.ndarray) -> np.ndarray:
        self._paths = None
        return super().add_anchors(belief, cells)

    def rebuild(self, belief: np.ndarray) -> None:
        super().rebuild(belief)
        self._paths = None

    def shortest_paths(self, source: int) -> tuple[np.ndarray, np.ndarray]:
        if self._paths is None or self._paths[0] != source:
            self._paths = (int(source), *super().shortest_paths(source))
        return self._paths[1], self._paths[2]


@dataclass
class _Choice:
    waypoint: tuple[int, int]
    goal: tuple[int, int]
    path: list[tuple[float, float]]
    source: str


@dataclass
class _Track:
    goal: tuple[float, float]
    best: float
    since: float
    last: int  # the engine's update count when this goal was last chosen
    arrived: float | None = None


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


def _path_length(xy: tuple[float, float], path: list[tuple[float, float]]) -> float:
    """Metres from ``xy`` along the polyline ``path``."""
    pts = np.asarray([xy, *path], dtype=np.float64)
    return float(np.hypot(*np.diff(pts, axis=0).T).sum())


def _sent_decimal(value: float) -> float:
    """``value``, or where it is exactly a float32 (a ROS message's ``float32`` field: the
    OccupancyGrid's resolution), the shortest decimal that float32 stands for (0.03 for
    0.029999999329447746); a float64 that is no float32 (0.03 itself) is kept as it is."""
    single = np.float32(value)
    if not np.isfinite(single) or float(single) != value:
        return value
    return float(str(single))  # numpy prints a float32 as its shortest round-tripping decimal


#: How far (in the grid's cells) an origin may lie off the first grid's cell lattice and still
#: be taken as on it: float rounding of origins computed in float32, not a shifted map.
LATTICE_TOLERANCE = 1e-4


def _on_lattice(value: float, anchor: float, cell: float) -> float:
    """``value`` moved onto ``anchor + k * cell`` when it lies within LATTICE_TOLERANCE cells of it."""
    k = (value - anchor) / cell
    n = round(k)
    return anchor + n * cell if abs(k - n) <= LATTICE_TOLERANCE and k != n else value


def _pose_xy(pose: Sequence[float]) -> tuple[float, float] | None:
    values = [float(v) for v in pose]
    if len(values) not in (2, 3):
        raise ValueError(f"pose must be (x, y) or (x, y, yaw) in metres, got {pose!r}")
    if not all(math.isfinite(v) for v in values[:2]):
        return None
    return values[0], values[1]


class ExplorationEngine:
    """Plans exploration on the robot's own occupancy grid; see the module docstring.

    ``planner`` (optional) is a planner object to use instead of ``config.planner``.
    After each ``update``, ``state`` (the :class:`BeliefState`) and ``frame`` (the
    :class:`~deepexplore.sensing.occupancy.PlanningFrame`) describe the planning grid, and
    ``stats`` counts rebuilds by cause, blacklisted goals and fallbacks.
    """

    def __init__(self, config: EngineConfig | None = None, planner: Planner | None = None) -> None:
        self.config = config if config is not None else EngineConfig()
        self.planner = planner if planner is not None else make_planner(self.config.planner)
        if getattr(self.planner, "name", "") in PRIVILEGED_PLANNERS:
            raise ValueError(f"planner {self.planner.name!r} reads the ground-truth map, which a robot does not have")
        self.sim_config = self.config.sim_config  # set to the planning cell's by the first grid
        self._align = 1
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next ``update`` starts a new exploration."""
        self.state: BeliefState | None = None
        self.frame: PlanningFrame | None = None
        self._anchor: tuple[float, float] | None = None
        self._resolution = 0.0
        self._visited_m: set[tuple[float, float]] = set()
        self.blacklist_m: list[tuple[float, float]] = []
        self._start_m: tuple[float, float] | None = None
        self._tracks: list[_Track] = []  # progress records of the recently chosen goals
        # Where the robot stands and since when (it moved less than PROGRESS_M since then), and
        # why the last goal was blacklisted: "stalled" (the robot stood still through the goal's
        # whole progress_timeout), "timeout" (it moved, not towards the goal), "arrived" (it
        # stood at the goal, which its scans did not clear) or "external" (blacklist()).
        self._still_at: tuple[float, float] | None = None
        self._still_since = 0.0
        self._last_cause = ""
        self._planner_stale = True
        self._cell_frontiers: FrontierMap | None = None
        self.stats = {"updates": 0, "rebuild: flip": 0, "rebuild: growth": 0, "rebuild: relocate": 0,
                      "incremental": 0, "blacklisted": 0, "gap anchors": 0, "rescue": 0, "fallback": 0}

    # ------------------------------------------------------------------ the call
    def update(self, grid: OccupancyGrid, pose: Sequence[float], stamp: float | None = None) -> Plan:
        """Plan from the robot's latest ``grid`` and ``pose`` ((x, y[, yaw]) in metres in the
        grid's frame; yaw is not used). ``stamp`` is the time in seconds (the message's
        stamp; default: the monotonic clock), read by the progress timeout. Bad poses and
        stamps do not raise: a pose that is not finite or lies off the map by more than
        ``snap_radius``, and a stamp that is not a finite number (NaN would keep the progress
        timeout from ever firing), give a ``stuck`` plan whose ``reason`` says why."""
        if not isinstance(grid, OccupancyGrid):
            raise TypeError(f"grid must be an OccupancyGrid, got {type(grid).__name__}")
        t0 = time.perf_counter()
        self.stats["updates"] += 1
        xy = _pose_xy(pose)
        now = time.monotonic() if stamp is None else _stamp_seconds(stamp)
        grid = self._exact(grid)
        frame = self._frame_for(grid)
        belief = planning_belief(grid, frame, float(self.config.free_fraction), self.config.robot_radius)
        t1 = time.perf_counter()
        if xy is None:
            return self._finish(Plan("stuck", f"the pose {tuple(pose)!r} is not finite"), t0, t1, t1)
        if now is None:  # a NaN time would never let the progress timeout fire
            return self._finish(Plan("stuck", f"the stamp {stamp!r} is not a finite time in seconds (the message's "
                                              "stamp, or None for the monotonic clock)"), t0, t1, t1)
        if self._start_m is None:
            self._start_m = xy
        if self._still_at is None or math.hypot(xy[0] - self._still_at[0], xy[1] - self._still_at[1]) > PROGRESS_M:
            self._still_at, self._still_since = xy, now
        cell, note = self._snap(belief, frame, xy)
        if cell is None:
            return self._finish(Plan("stuck", note), t0, t1, t1)
        kind = self._sync(frame, belief, cell)
        kind = self._locate(cell, kind)
        self._join_gaps(cell)
        self._mark_visited()
        t2 = time.perf_counter()
        plan = self._decide(now, xy, cell)
        plan.graph_update = kind
        if note:
            plan.reason = f"{plan.reason}; {note}"
        return self._finish(plan, t0, t1, t2)

    @staticmethod
    def _finish(plan: Plan, t0: float, t1: float, t2: float) -> Plan:
        t3 = time.perf_counter()
        plan.resample_s, plan.update_s, plan.decide_s, plan.total_s = t1 - t0, t2 - t1, t3 - t2, t3 - t0
        return plan

    # ------------------------------------------------------------------ steps 1-3
    def _exact(self, grid: OccupancyGrid) -> OccupancyGrid:
        """``grid`` with its resolution as the decimal it was sent as, and its origin on the lattice
        of the first grid's cells where it lies within rounding of it.

        ``nav_msgs/OccupancyGrid`` carries the resolution as a float32: a 0.03 m map arrives as
        0.029999999329447746 m. Planning cells of three such cells, laid from the first grid's
        origin, then drift from the fine cells by 2e-8 of a cell per cell: 15 m from the origin
        every fine cell overlaps its neighbouring planning cell by a sliver, so walls grow by a
        planning cell (the conservative rule: any occupied share blocks), and the planning frame
        gains a row of unknown slivers beyond the map's edge whose free neighbours are frontiers
        no scan can clear (the warehouse map's bottom edge: 161 of them, and the robot drove
        between them for ever)."""
        r = _sent_decimal(grid.resolution)
        origin = grid.origin
        if self._anchor is not None:
            origin = tuple(_on_lattice(v, a, r) for v, a in zip(origin[:2], self._anchor, strict=True)) + origin[2:]
        if r == grid.resolution and origin == grid.origin:
            return grid
        return OccupancyGrid(grid.data, r, origin, grid.free_thresh, grid.occupied_thresh)

    def _frame_for(self, grid: OccupancyGrid) -> PlanningFrame:
        if self._anchor is None:
            self._anchor = (grid.origin[0], grid.origin[1])
            # Metric profiles plan on the cell chosen from this grid and the robot (or planning_cell).
            self.sim_config = cfg = self.config.sim_config.for_map(grid.resolution)
            self._resolution = float(cfg.resolution) if cfg.metric else grid.resolution
            spacing = cfg.node_spacing
            self._align = int(spacing) if spacing is not None and float(spacing).is_integer() else 1
        self._check_size(grid)
        return frame_covering(grid, self._resolution, self._anchor, self._align)

    def _check_size(self, grid: OccupancyGrid) -> None:
        """Refuse (GridError) a planning grid or an inflation too large to hold, from the sizes,
        before anything of that size is allocated; the message names the limit."""
        R, r = self._resolution, grid.resolution
        cells = (grid.width * r / R + self._align + 2) * (grid.height * r / R + self._align + 2)
        if cells > MAX_PLANNING_CELLS:
            raise GridError(f"the {grid.width * r:g} m x {grid.height * r:g} m grid on {R:g} m planning cells would "
                            f"be {cells:,.0f} cells, more than MAX_PLANNING_CELLS = {MAX_PLANNING_CELLS:,}; plan on "
                            "coarser cells (planning_cell) or send a smaller map")
        inflation = self.config.robot_radius / min(r, R)
        if inflation > MAX_INFLATION_CELLS:
            raise GridError(f"robot_radius {self.config.robot_radius:g} m is {inflation:,.0f} cells of this "
                            f"{min(r, R):g} m grid, more than MAX_INFLATION_CELLS = {MAX_INFLATION_CELLS}")

    def _snap(self, belief: np.ndarray, frame: PlanningFrame,
              xy: tuple[float, float]) -> tuple[tuple[int, int] | None, str]:
        """(free cell to plan from, note); (None, why) when there is none within snap_radius."""
        R = frame.resolution
        h, w = frame.shape
        reach = self.config.snap_radius + R
        x0, y0 = frame.corner
        if not (x0 - reach <= xy[0] <= x0 + w * R + reach and y0 - reach <= xy[1] <= y0 + h * R + reach):
            # Farther off the map than any snap (and, at 1e308 m, no cell index at all).
            return None, (f"the robot at ({xy[0]:.6g}, {xy[1]:.6g}) is outside the map (x {x0:.2f} to "
                          f"{x0 + w * R:.2f}, y {y0:.2f} to {y0 + h * R:.2f} m) by more than snap_radius "
                          f"{self.config.snap_radius:g} m")
        col, row = frame.cell_of(*xy)
        if frame.contains(col, row) and belief[row, col] == FREE:
            return (col, row), ""
        n = int(math.ceil(self.config.snap_radius / R)) + 1
        r0, r1, c0, c1 = max(0, row - n), min(h, row + n + 1), max(0, col - n), min(w, col + n + 1)
        rows, cols = np.nonzero(belief[r0:r1, c0:c1] == FREE) if r0 < r1 and c0 < c1 else ((), ())
        where = ("outside the map" if not frame.contains(col, row)
                 else "in an (inflated) obstacle" if belief[row, col] != UNKNOWN else "on unknown cells")
        if len(rows):
            centres = frame.world_of_cells(np.stack([cols + c0, rows + r0], axis=1))
            d = np.hypot(centres[:, 0] - xy[0], centres[:, 1] - xy[1])
            i = int(np.argmin(d))
            if d[i] <= self.config.snap_radius + 1e-9:
                cell = (int(cols[i] + c0), int(rows[i] + r0))
                return cell, (f"the robot at ({xy[0]:.2f}, {xy[1]:.2f}) is {where}: planning from the free cell "
                              f"at ({centres[i, 0]:.2f}, {centres[i, 1]:.2f}), {d[i]:.2f} m away")
        return None, (f"the robot at ({xy[0]:.2f}, {xy[1]:.2f}) is {where} and no free cell lies within "
                      f"snap_radius {self.config.snap_radius:g} m (robot radius {self.config.robot_radius:g} m)")

    def _sync(self, frame: PlanningFrame, belief: np.ndarray, cell: tuple[int, int]) -> str:
        """Bring frontiers and graph up to ``belief``; return what was done."""
        st = self.state
        if st is None or frame != self.frame:
            kind = "init" if st is None else "rebuild: growth"
            self._rebuild(frame, belief, cell)
            return kind
        changed = belief != st.belief
        if not changed.any():
            return "unchanged"
        if (st.belief[changed] == FREE).any():
            # A free cell stopped being free: clear edges may now be blocked and nodes stand in
            # walls, which the incremental update (known cells never change) cannot undo.
            self._rebuild(frame, belief, cell)
            return "rebuild: flip"
        rows, cols = np.nonzero(changed.any(axis=1))[0], np.nonzero(changed.any(axis=0))[0]
        box = (int(cols[0]), int(cols[-1]), int(rows[0]), int(rows[-1]))
        st.belief = belief
        st.frontiers.update(belief, box)
        if self._cell_frontiers is not st.frontiers:
            self._cell_frontiers.update(belief, box)
        st.graph.update_all(belief, st.frontiers, box)
        self._mark_blacklisted()
        return "incremental"

    def _rebuild(self, frame: PlanningFrame, belief: np.ndarray, cell: tuple[int, int]) -> None:
        """Frontiers and graph from scratch, the robot's cell as the graph's extra node."""
        cfg = self.sim_config
        frontiers = FrontierMap(belief, cfg.frontier_block)
        # Done is decided on frontier cells (blocks of one cell), whatever blocks the planners use.
        self._cell_frontiers = frontiers if frontiers.block == 1 else FrontierMap(belief, 1)
        graph = _Graph(frame.shape, cell, cfg)
        h, w = frame.shape
        graph.update_all(belief, frontiers, (0, w - 1, 0, h - 1))
        self._keep_anchors(graph, belief, frontiers, frame)
        if self.state is None:
            self.state = BeliefState(cfg, belief, frontiers, graph)
        else:
            self.state.belief, self.state.frontiers, self.state.graph = belief, frontiers, graph
        self.frame = frame
        self._planner_stale = True
        self._remark_visited()
        self._mark_blacklisted()

    def _keep_anchors(self, graph: InformativeGraph, belief: np.ndarray, frontiers: FrontierMap,
                      frame: PlanningFrame) -> None:
        """Lay the old graph's anchor nodes (doors joined, rescues) again in the rebuilt one, at
        the same places in metres where they are still free: a rebuild (SLAM flipped a cell, the
        grid grew) then changes the graph only where the map changed, not wherever the gaps
        would be joined again from the robot's new position."""
        old = self.state.graph if self.state is not None else None
        if old is None or not old.num_anchors:
            return
        anchors = old.coords[: old.n][old.keys[: old.n] > old.num_lattice]
        cells = np.asarray([frame.cell_of(x, y) for x, y in self.frame.world_of_cells(anchors)], dtype=np.int64)
        h, w = frame.shape
        inside = (cells[:, 0] >= 0) & (cells[:, 0] < w) & (cells[:, 1] >= 0) & (cells[:, 1] < h)
        cells = cells[inside]
        cells = cells[belief[cells[:, 1], cells[:, 0]] == FREE]
        if len(cells):
            graph.add_anchors_all(belief, frontiers, cells)

    def _locate(self, cell: tuple[int, int], kind: str) -> str:
        """Set the robot's node: the nearest node a clear segment from the robot reaches,
        else the robot's own cell as the extra node of a rebuilt graph."""
        st = self.state
        node = self._nearest_clear_node(cell)
        if node is None:
            self._rebuild(self.frame, st.belief, cell)
            kind = "rebuild: relocate"
            node = self._nearest_clear_node(cell)
        if kind.startswith("rebuild"):
            self.stats[kind] += 1
        elif kind == "incremental":
            self.stats[kind] += 1
        g = st.graph
        st.current = int(node)
        st.position = cell
        st.at_node = bool(np.abs(g.coords[node] - np.asarray(cell)).max() <= 1)
        return kind

    def _spacing(self) -> float:
        return lattice_spacing(self.frame.shape, self.sim_config)

    def _join_gaps(self, cell: tuple[int, int]) -> None:
        """The simulator's rule (``Explorer.join_gaps``): nodes the robot reaches on the grid
        but not on the graph get anchors through the gap (a door off the lattice)."""
        if self.sim_config.connect_gaps:
            st = self.state
            added = connect_reachable(st.graph, st.belief, st.frontiers, cell, st.current, self._spacing())
            if added:
                self.stats["gap anchors"] += added
                self._remark_visited()  # anchors laid again after a rebuild keep their guidepost

    def _nearest_clear_node(self, cell: tuple[int, int]) -> int | None:
        st = self.state
        g = st.graph
        c = g.coords[: g.n]
        d2 = ((c - np.asarray(cell)) ** 2).sum(axis=1)
        xs = g.xs
        spacing = float(np.diff(xs).max()) if len(xs) > 1 else float(max(st.belief.shape))
        near = np.nonzero(d2 <= (2.0 * spacing) ** 2)[0]
        for i in near[np.argsort(d2[near], kind="stable")][:16]:
            if segment_clear(st.belief, cell[0], cell[1], c[i, 0], c[i, 1]):
                return int(i)
        return None

    # ------------------------------------------------------------------ guidepost, blacklist
    def _mark_visited(self) -> None:
        st = self.state
        if st.at_node:
            st.graph.mark_visited(st.current)
            x, y = self.frame.world_of(*st.graph.coords[st.current])
            self._visited_m.add((round(x, 3), round(y, 3)))

    def _nodes_near(self, points_m: list[tuple[float, float]] | set, radius_cells: float) -> np.ndarray:
        """Indices of graph nodes within ``radius_cells`` of any of the map-frame points."""
        st = self.state
        g = st.graph
        if not points_m or g.n == 0:
            return np.zeros(0, dtype=np.int64)
        f = self.frame
        pts = np.asarray(sorted(points_m), dtype=np.float64)
        cells = np.stack([(pts[:, 0] - f.corner[0]) / f.resolution - 0.5,
                          f.shape[0] - 0.5 - (pts[:, 1] - f.corner[1]) / f.resolution], axis=1)
        hits = cKDTree(g.coords[: g.n]).query_ball_point(cells, radius_cells + 1e-9)
        return np.unique(np.concatenate([np.asarray(h, dtype=np.int64) for h in hits]))

    def _remark_visited(self) -> None:
        g = self.state.graph
        for i in self._nodes_near(self._visited_m, 1.0):
            g.mark_visited(int(i))

    def _mark_blacklisted(self) -> None:
        g = self.state.graph
        for i in self._nodes_near(self.blacklist_m, self.config.blacklist_radius / self.frame.resolution):
            if not g.visited_keys[g.keys[i]]:
                g.mark_visited(int(i))

    # ------------------------------------------------------------------ step 4
    def _frontier_targets(self, dist: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
        """(M, 2) frontier cells that keep the exploration going, and what was left out.

        Two tiers, as the simulator's rescue (:mod:`deepexplore.graph.anchors`): frontier cells
        (the frontier rule: 2 to 7 unknown cells around), else any reachable free cell that
        touches unknown space (a pocket of one or two unknown cells behind a pillar is no
        frontier by that rule, but a robot there sees into it). Blacklisted goals are skipped
        in both, so a cell that the robot's scans cannot clear ends in the blacklist, not in
        an endless loop."""
        f = self._cell_frontiers.frontier
        by, bx = np.nonzero(f)
        counts = {"frontier": len(by), "small": 0, "unreachable": 0, "blacklisted": 0}
        cells = np.stack([bx, by], axis=1).astype(np.int64)
        big = np.ones(len(cells), dtype=bool)
        if self.config.min_frontier_size > 0 and len(cells):
            labels, _ = ndimage.label(f, structure=_EIGHT)
            size_m = np.bincount(labels.ravel()) * self.frame.resolution
            big = size_m[labels[by, bx]] >= self.config.min_frontier_size - 1e-9
        reach = dist[cells[:, 1], cells[:, 0]] >= 0
        black = self._blacklisted(cells)
        counts.update(small=int((~big).sum()), unreachable=int((big & ~reach).sum()),
                      blacklisted=int((big & reach & black).sum()))
        keep = cells[big & reach & ~black]
        if len(keep) or counts["small"]:
            return keep, counts
        edges = edge_cells(self.state.belief, dist)
        black = self._blacklisted(edges)
        counts["edge"] = int((~black).sum())
        counts["blacklisted"] += int(black.sum())
        return edges[~black], counts

    def _blacklisted(self, cells: np.ndarray) -> np.ndarray:
        """Which of the (M, 2) planning cells lie within blacklist_radius of a blacklisted goal."""
        if not self.blacklist_m or len(cells) == 0:
            return np.zeros(len(cells), dtype=bool)
        xy = self.frame.world_of_cells(cells)
        pts = np.asarray(self.blacklist_m)
        near = np.hypot(xy[:, None, 0] - pts[None, :, 0], xy[:, None, 1] - pts[None, :, 1])
        return (near <= self.config.blacklist_radius).any(axis=1)

    def _decide(self, now: float, xy: tuple[float, float], cell: tuple[int, int]) -> Plan:
        st = self.state
        dist, parent = grid_reach(st.belief, cell[0], cell[1])
        st.known_reachable = int((dist >= 0).sum())
        if self.config.progress_timeout is not None:
            self._blacklist_reached(dist, xy, now)
        if self._planner_stale:
            self.planner.reset(st)
            self._planner_stale = False
        for _ in range(4):
            targets, counts = self._frontier_targets(dist)
            if len(targets) == 0:
                if counts["blacklisted"] and self._last_cause == "stalled":
                    return self._stalled(now, counts)
                return self._done(xy, counts)
            choice = self._choose(dist, parent, targets)
            goal_m = self.frame.world_of(*choice.goal)
            if self._progress_ok(goal_m, _path_length(xy, choice.path), now):
                return self._exploring(choice, xy, len(targets))
            self.blacklist_m.append(goal_m)
            self.stats["blacklisted"] += 1
            self._mark_blacklisted()
            self._planner_stale = True
            self.planner.reset(st)
        return Plan("stuck", f"no progress towards any goal within progress_timeout "
                             f"{self.config.progress_timeout:g} s; {len(self.blacklist_m)} goals blacklisted")

    def _choose(self, dist: np.ndarray, parent: np.ndarray, targets: np.ndarray) -> _Choice:
        """The planner's waypoint on the graph. Where it finds none, the simulator's rescue: anchor
        nodes along the grid path to the nearest reachable frontier target, and the planner asks
        again on that graph (``source="planner"``), else the robot heads for the anchored node
        (``"rescue"``). Where the graph cannot route there even so, the nearest reachable
        frontier on the grid (``"fallback"``)."""
        st = self.state

        def rescue() -> int | None:
            path = grid_path(parent, st.belief.shape, nearest_target(dist, targets))
            node = anchor_path(st.graph, st.belief, st.frontiers, path, st.current, self._spacing())
            if node is None or node == st.current:
                return None
            self.stats["rescue"] += 1
            return node

        choice, source = decide(self._planner_choice, rescue)
        if source == "planner":
            return choice
        if source == "rescue":
            xy = tuple(st.graph.coords[choice])
            return _Choice(xy, xy, self._graph_path(choice), "rescue")
        self.stats["fallback"] += 1
        target = nearest_target(dist, targets)
        return _Choice(target, target, self._grid_path(parent, target), "fallback")

    def _planner_choice(self) -> _Choice | None:
        st = self.state
        g = st.graph
        node = self.planner.plan(st)
        if node is None or not 0 <= node < g.n or node == st.current:
            return None
        goal = self.planner.goal_node(st) if hasattr(self.planner, "goal_node") else None
        goal = int(node) if goal is None or not 0 <= goal < g.n else int(goal)
        return _Choice(tuple(g.coords[node]), tuple(g.coords[goal]), self._graph_path(goal), "planner")

    def _graph_path(self, goal: int) -> list[tuple[float, float]]:
        g = self.state.graph
        src = self.state.current
        d, pred = g.shortest_paths(src)
        nodes = [goal]
        if np.isfinite(d[goal]):
            while nodes[-1] != src and pred[nodes[-1]] >= 0:
                nodes.append(int(pred[nodes[-1]]))
        else:
            nodes.append(src)
        return [tuple(p) for p in self.frame.world_of_cells(g.coords[nodes[::-1]]).tolist()]

    def _grid_path(self, parent: np.ndarray, target: tuple[int, int]) -> list[tuple[float, float]]:
        path = grid_path(parent, self.state.belief.shape, target)
        g = self.state.graph
        step = max(1, int(np.diff(g.xs).max())) if len(g.xs) > 1 else 1
        keep = np.r_[np.arange(0, len(path), step), [len(path) - 1] if (len(path) - 1) % step else []]
        return [tuple(p) for p in self.frame.world_of_cells(path[keep.astype(np.int64)]).tolist()]

    def _progress_ok(self, goal: tuple[float, float], d: float, now: float) -> bool:
        """explore_lite's progress rule on the path length ``d`` to ``goal``; False when the
        goal is due for the blacklist."""
        if self.config.progress_timeout is None:
            return True
        decision = self.stats["updates"]
        # A goal reached is kept until it is cleared or blacklisted (_blacklist_reached), chosen or not.
        self._tracks = [t for t in self._tracks if decision - t.last <= TRACK_DECISIONS or t.arrived is not None]
        tr = next((t for t in self._tracks
                   if math.hypot(goal[0] - t.goal[0], goal[1] - t.goal[1]) <= self.frame.resolution + 1e-9), None)
        if tr is None:
            self._tracks.append(_Track(goal, d, now, decision, now if d <= self.frame.resolution else None))
            return True
        tr.last = decision
        if d <= self.frame.resolution:
            tr.arrived = now if tr.arrived is None else tr.arrived
        if d < tr.best - PROGRESS_M:
            tr.best, tr.since = d, now
        arrived = tr.arrived is not None and now - tr.arrived >= min(ARRIVED_S, self.config.progress_timeout)
        if arrived or now - tr.since >= self.config.progress_timeout:
            self._tracks.remove(tr)
            self._last_cause = ("arrived" if arrived else "stalled" if self._still_since <= tr.since
                                else "timeout")
            return False
        return True

    def _blacklist_reached(self, dist: np.ndarray, xy: tuple[float, float], now: float) -> bool:
        """Blacklist each goal the robot reached ``ARRIVED_S`` ago that is still a frontier target,
        whether or not the planner still chooses it; forget those that were cleared. Its scans
        from the goal itself, in the maps of those seconds, did not clear it: no scan will (the
        map's edge, a sliver of unknown behind a wall). Without this, a planner that moves on
        from each such goal to the next (the nearest frontier along a row of them) drives
        along them for ever: the arrival rule of ``_progress_ok`` only fires while the goal
        is still chosen. True when a goal was blacklisted."""
        R = self.frame.resolution
        for t in self._tracks:  # reached between two decisions, and left for the next goal at once
            if t.arrived is None and math.hypot(xy[0] - t.goal[0], xy[1] - t.goal[1]) <= R + 1e-9:
                t.arrived = now
        wait = min(ARRIVED_S, self.config.progress_timeout)
        due = [t for t in self._tracks if t.arrived is not None and now - t.arrived >= wait]
        if not due:
            return False
        targets, _ = self._frontier_targets(dist)
        cells = self.frame.world_of_cells(targets) if len(targets) else np.zeros((0, 2))
        added = False
        decision = self.stats["updates"]
        for t in due:
            if len(cells) and (np.hypot(cells[:, 0] - t.goal[0], cells[:, 1] - t.goal[1]) <= R + 1e-9).any():
                self._tracks.remove(t)
                self.blacklist_m.append(t.goal)
                self.stats["blacklisted"] += 1
                self._last_cause = "arrived"
                added = True
            elif decision - t.last > TRACK_DECISIONS:  # cleared and left: forget it
                self._tracks.remove(t)
            # (still chosen and no frontier cell: _progress_ok's own arrival rule judges it)
        if added:
            self._mark_blacklisted()
            self._planner_stale = True
        return added

    def _stalled(self, now: float, counts: dict[str, int]) -> Plan:
        """``stuck``: every reachable frontier cell left lies near a blacklisted goal, and the
        last goal was blacklisted because the robot stood still through its whole progress
        timeout. That is a robot that does not move (a jammed wheel, a controller that ignores
        the waypoints), not an explored map: done would end the exploration with frontiers left."""
        x, y = self._still_at
        return Plan("stuck", f"the robot made no progress towards any goal: it has stood within {PROGRESS_M:g} m of "
                             f"({x:.2f}, {y:.2f}) for {now - self._still_since:.0f} s while its goals were "
                             f"blacklisted by progress_timeout {self.config.progress_timeout:g} s "
                             f"({len(self.blacklist_m)} goals blacklisted); {counts['blacklisted']} reachable "
                             f"frontier cells are left, all near a blacklisted goal (is the robot driving to "
                             f"the waypoints?)")

    def _exploring(self, choice: _Choice, xy: tuple[float, float], frontiers: int) -> Plan:
        f = self.frame
        wp, goal = f.world_of(*choice.waypoint), f.world_of(*choice.goal)
        d = math.hypot(goal[0] - xy[0], goal[1] - xy[1])
        how = {"planner": "graph planner " + getattr(self.planner, "name", "?"),
               "rescue": "rescue (the planner found no target; anchor nodes laid to the nearest frontier)",
               }.get(choice.source, "grid fallback (the planner found no target on its graph)")
        return Plan("exploring", f"{how}: frontier goal at ({goal[0]:.2f}, {goal[1]:.2f}), {d:.1f} m away; "
                                 f"{frontiers} reachable frontier cells",
                    waypoint=wp, goal=goal, path=choice.path, source=choice.source, frontiers=frontiers)

    def _done(self, xy: tuple[float, float], counts: dict[str, int]) -> Plan:
        self._tracks = []
        left = [f"{v} {k}" for k, v in counts.items() if k != "frontier" and v]
        reason = (f"no reachable frontier left for a robot of radius {self.config.robot_radius:g} m"
                  + (f" (frontier cells left out: {', '.join(left)})" if left else ""))
        start = self._start_m
        if self.config.return_to_start and start is not None:
            if math.hypot(start[0] - xy[0], start[1] - xy[1]) > self.frame.resolution:
                return Plan("done", reason + "; returning to the start", waypoint=start, goal=start,
                            path=[xy, start], source="return")
            reason += "; back at the start"
        return Plan("done", reason)

    def blacklist(self, goal: Sequence[float]) -> None:
        """Never choose ``goal`` ((x, y) metres in the map frame) again, nor a node or frontier
        cell within ``blacklist_radius`` of it: a goal the robot's controller gave up on (a
        move_base abort; explore_lite blacklists it too). Takes effect from the next
        :meth:`update`; call it between updates, not from another thread during one."""
        x, y = float(goal[0]), float(goal[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"a blacklisted goal must be a finite (x, y) in metres, got {tuple(goal)!r}")
        self.blacklist_m.append((x, y))
        self.stats["blacklisted"] += 1
        self._last_cause = "external"
        if self.state is not None:
            self._mark_blacklisted()
            self._planner_stale = True  # its committed goal may be the one given up on

    # ------------------------------------------------------------------ visualisation
    def frontiers_m(self) -> np.ndarray:
        """(M, 2) map-frame centres in metres of the current frontier blocks (all of them)."""
        if self.state is None:
            return np.zeros((0, 2))
        fm = self.state.frontiers
        pts = fm.points().astype(np.float64) + (fm.block - 1) / 2.0
        return self.frame.world_of_cells(pts)

    def graph_m(self) -> tuple[np.ndarray, np.ndarray]:
        """((N, 2) node positions in metres, (E, 2) directed edges as node index pairs)."""
        if self.state is None:
            return np.zeros((0, 2)), np.zeros((0, 2), dtype=np.int64)
        g = self.state.graph
        return self.frame.world_of_cells(g.coords[: g.n]), g.edges()
