"""The belief-only planning engine: the robot's occupancy grid and pose in, the next waypoint out.

:class:`ExplorationEngine` is what a robot runs (the ROS node is a thin shell over it). Each
:meth:`~ExplorationEngine.update` takes the robot's own SLAM grid (ROS OccupancyGrid
semantics, any resolution; :mod:`deepexplore.sensing.occupancy`) and its pose in metres, and

1. **resamples** the grid (its float32 resolution read as the decimal it was sent as, see
   :meth:`~deepexplore.online.grid_sync.GridSync.exact`) conservatively onto the profile's
   planning grid (a wall never opens; the planning cell chosen from the grid's resolution and
   ``robot_radius``) and blocks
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
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from deepexplore.config import SimConfig
from deepexplore.graph.anchors import anchor_path
from deepexplore.online.belief_state import BeliefState
from deepexplore.online.engine_config import (
    MAX_ROBOT_RADIUS,
    MIN_PLANNING_CELL,
    PRIVILEGED_PLANNERS,
    STATUSES,
    EngineConfig,
    Plan,
    _pose_xy,
    _stamp_seconds,
    parse_pose,
    privileged,
)
from deepexplore.online.goal_watch import ARRIVED_S, PROGRESS_M, TRACK_DECISIONS, GoalWatch
from deepexplore.online.grid_sync import LATTICE_TOLERANCE, MAX_INFLATION_CELLS, MAX_PLANNING_CELLS, GridSync
from deepexplore.planners import make_planner
from deepexplore.planners.base import Planner
from deepexplore.sensing.occupancy import OccupancyGrid, PlanningFrame, planning_belief
from deepexplore.sensing.reach import edge_cells, grid_path, grid_reach, nearest_target
from deepexplore.sim.stepper import decide

# The engine and the names that lived here before its parts moved out, still importable from
# here: the limits are documented as this module's constants (docs/robot.md), callers import the rest.
__all__ = ["ARRIVED_S", "LATTICE_TOLERANCE", "MAX_INFLATION_CELLS", "MAX_PLANNING_CELLS", "MAX_ROBOT_RADIUS",
           "MIN_PLANNING_CELL", "PRIVILEGED_PLANNERS", "PROGRESS_M", "STATUSES", "TRACK_DECISIONS", "BeliefState",
           "EngineConfig", "ExplorationEngine", "Plan", "parse_pose", "privileged"]

_EIGHT = np.ones((3, 3), dtype=bool)


@dataclass
class _Choice:
    waypoint: tuple[int, int]
    goal: tuple[int, int]
    path: list[tuple[float, float]]
    source: str


def _path_length(xy: tuple[float, float], path: list[tuple[float, float]]) -> float:
    """Metres from ``xy`` along the polyline ``path``."""
    pts = np.asarray([xy, *path], dtype=np.float64)
    return float(np.hypot(*np.diff(pts, axis=0).T).sum())


class ExplorationEngine:
    """Plans exploration on the robot's own occupancy grid; see the module docstring.

    ``planner`` (optional) is a planner object to use instead of ``config.planner``.
    After each ``update``, ``state`` (the :class:`BeliefState`) and ``frame`` (the
    :class:`~deepexplore.sensing.occupancy.PlanningFrame`) describe the planning grid, and
    ``stats`` counts rebuilds by cause, blacklisted goals and fallbacks. Steps 1-3 are its
    :class:`~deepexplore.online.grid_sync.GridSync`'s, the blacklist and progress timeout its
    :class:`~deepexplore.online.goal_watch.GoalWatch`'s; the decision (step 4) is its own.
    """

    def __init__(self, config: EngineConfig | None = None, planner: Planner | None = None) -> None:
        self._config = config if config is not None else EngineConfig()
        self.planner = planner if planner is not None else make_planner(self.config.planner)
        if getattr(self.planner, "name", "") in PRIVILEGED_PLANNERS:
            raise ValueError(f"planner {self.planner.name!r} reads the ground-truth map, which a robot does not have")
        self._goals = GoalWatch(self.config)
        self._planning = GridSync(self.config, self._goals)
        self.reset()

    @property
    def config(self) -> EngineConfig:
        """The engine's settings."""
        return self._config

    @config.setter
    def config(self, config: EngineConfig) -> None:
        # The ROS node swaps in new settings at runtime (dynamic_reconfigure): the parts read them too.
        self._config = self._planning.config = self._goals.config = config

    def reset(self) -> None:
        """Forget everything: the next ``update`` starts a new exploration."""
        self._planning.reset()
        self._goals.reset()
        self._start_m: tuple[float, float] | None = None
        self._planner_stale = True
        self.stats = {"updates": 0, "rebuild: flip": 0, "rebuild: growth": 0, "rebuild: relocate": 0,
                      "incremental": 0, "blacklisted": 0, "gap anchors": 0, "rescue": 0, "fallback": 0}

    @property
    def state(self) -> BeliefState | None:
        """What the planner reads (None before the first grid)."""
        return self._planning.state

    @property
    def frame(self) -> PlanningFrame | None:
        """The planning grid's frame (None before the first grid)."""
        return self._planning.frame

    @property
    def sim_config(self) -> SimConfig:
        """The profile at the planning cell the first grid chose (before it: ``config.sim_config``)."""
        return self._planning.sim_config

    @property
    def blacklist_m(self) -> list[tuple[float, float]]:
        """The blacklisted goals, (x, y) metres in the map frame, in the order they were blacklisted."""
        return self._goals.blacklist_m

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
        grid = self._planning.exact(grid)
        frame = self._planning.frame_for(grid)
        belief = planning_belief(grid, frame, float(self.config.free_fraction), self.config.robot_radius)
        t1 = time.perf_counter()
        if xy is None:
            return self._finish(Plan("stuck", f"the pose {tuple(pose)!r} is not finite"), t0, t1, t1)
        if now is None:  # a NaN time would never let the progress timeout fire
            return self._finish(Plan("stuck", f"the stamp {stamp!r} is not a finite time in seconds (the message's "
                                              "stamp, or None for the monotonic clock)"), t0, t1, t1)
        if self._start_m is None:
            self._start_m = xy
        self._goals.note_pose(xy, now)
        cell, note = self._planning.snap(belief, frame, xy)
        if cell is None:
            return self._finish(Plan("stuck", note), t0, t1, t1)
        kind = self._planning.locate(cell, self._planning.sync(frame, belief, cell))
        if kind.startswith("rebuild") or kind == "init":
            self._planner_stale = True  # its memory holds node indices of the old graph
        if kind.startswith("rebuild"):
            self.stats[kind] += 1
        elif kind == "incremental":
            self.stats[kind] += 1
        added = self._planning.join_gaps(cell)
        if added:
            self.stats["gap anchors"] += added
        self._planning.mark_visited()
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

    # ------------------------------------------------------------------ step 4
    def _frontier_targets(self, dist: np.ndarray) -> tuple[np.ndarray, dict[str, int]]:
        """(M, 2) frontier cells that keep the exploration going, and what was left out.

        Two tiers, as the simulator's rescue (:mod:`deepexplore.graph.anchors`): frontier cells
        (the frontier rule: 2 to 7 unknown cells around), else any reachable free cell that
        touches unknown space (a pocket of one or two unknown cells behind a pillar is no
        frontier by that rule, but a robot there sees into it). Blacklisted goals are skipped
        in both, so a cell that the robot's scans cannot clear ends in the blacklist, not in
        an endless loop."""
        f = self._planning.cell_frontiers.frontier
        by, bx = np.nonzero(f)
        counts = {"frontier": len(by), "small": 0, "unreachable": 0, "blacklisted": 0}
        cells = np.stack([bx, by], axis=1).astype(np.int64)
        big = np.ones(len(cells), dtype=bool)
        if self.config.min_frontier_size > 0 and len(cells):
            labels, _ = ndimage.label(f, structure=_EIGHT)
            size_m = np.bincount(labels.ravel()) * self.frame.resolution
            big = size_m[labels[by, bx]] >= self.config.min_frontier_size - 1e-9
        reach = dist[cells[:, 1], cells[:, 0]] >= 0
        black = self._goals.blacklisted(cells, self.frame)
        counts.update(small=int((~big).sum()), unreachable=int((big & ~reach).sum()),
                      blacklisted=int((big & reach & black).sum()))
        keep = cells[big & reach & ~black]
        if len(keep) or counts["small"]:
            return keep, counts
        edges = edge_cells(self.state.belief, dist)
        black = self._goals.blacklisted(edges, self.frame)
        counts["edge"] = int((~black).sum())
        counts["blacklisted"] += int(black.sum())
        return edges[~black], counts

    def _blacklist_reached(self, dist: np.ndarray, xy: tuple[float, float], now: float) -> None:
        """The goal watch's arrival rule (:meth:`~deepexplore.online.goal_watch.GoalWatch.blacklist_reached`)
        on this decision's frontier targets; the graph and the planner learn of what it blacklisted."""
        def targets_m() -> np.ndarray:
            targets, _ = self._frontier_targets(dist)
            return self.frame.world_of_cells(targets) if len(targets) else np.zeros((0, 2))

        added = self._goals.blacklist_reached(xy, now, self.stats["updates"], self.frame.resolution, targets_m)
        if added:
            self.stats["blacklisted"] += added
            self._planning.mark_blacklisted()
            self._planner_stale = True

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
                if counts["blacklisted"] and self._goals.last_cause == "stalled":
                    return self._stalled(now, counts)
                return self._done(xy, counts)
            choice = self._choose(dist, parent, targets)
            goal_m = self.frame.world_of(*choice.goal)
            if self._goals.progress_ok(goal_m, _path_length(xy, choice.path), now, self.stats["updates"],
                                      self.frame.resolution):
                return self._exploring(choice, xy, len(targets))
            self.blacklist_m.append(goal_m)
            self.stats["blacklisted"] += 1
            self._planning.mark_blacklisted()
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
            node = anchor_path(st.graph, st.belief, st.frontiers, path, st.current, self._planning.spacing())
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

    def _stalled(self, now: float, counts: dict[str, int]) -> Plan:
        """``stuck``: every reachable frontier cell left lies near a blacklisted goal, and the
        last goal was blacklisted because the robot stood still through its whole progress
        timeout. That is a robot that does not move (a jammed wheel, a controller that ignores
        the waypoints), not an explored map: done would end the exploration with frontiers left."""
        x, y = self._goals.still_at
        return Plan("stuck", f"the robot made no progress towards any goal: it has stood within {PROGRESS_M:g} m of "
                             f"({x:.2f}, {y:.2f}) for {now - self._goals.still_since:.0f} s while its goals were "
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
        self._goals.tracks = []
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
        self._goals.last_cause = "external"
        if self.state is not None:
            self._planning.mark_blacklisted()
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
