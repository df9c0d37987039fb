"""Episodes through the robot engine, what a robot runs, on a simulated robot; and
:func:`run_episode`, the one entry point for an episode in any motion.

:func:`run_engine_episode` plays one exploration as a robot running
:class:`~deepexplore.online.ExplorationEngine` would: a :class:`SimRobot` at the map's own
resolution scans with the profile's lidar and publishes its belief as an OccupancyGrid; the
engine plans from that grid and the pose alone (no ground truth); the robot drives the plan's
path to its next node (a rescue's or the grid fallback's path to its end), scanning at every
point of it, and asks again there, until the engine says ``done`` or ``stuck``.
``deepexplore benchmark`` runs its episodes so on metric maps (``--motion engine`` elsewhere),
for the planners a robot can run (every planner but the privileged oracle and rollout).

Metres and seconds: distance is the length of the driven polylines, the makespan that
distance at the profile's ``robot_speed`` plus the engine's planning time plus, for each
plan the robot reached in less than ``replan_period_s``, the wait for the next planning cycle
(the engine's clock, which its progress timeout and goal blacklist read, is this simulated
time). Done, as in every loop, is the coverage criterion (:meth:`SimConfig.covered`, 99 % of
the reachable area on the large profile): ``distance_m`` and ``makespan_s`` are where it first
held. The robot cannot know it and drives on until the engine says done on its belief (no
frontier left that it can reach): ``robot_done_m`` and ``robot_done_s``. ``explored`` is of
the planning grid's reachable area (:func:`deepexplore.sim.explorer.planning_reachable`),
``explored_disc`` of what a disc of ``robot_radius`` can reach on the map's own cells.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from deepexplore.config import ENGINE_MOTION, SimConfig, check_motion, default_motion
from deepexplore.graph.informative import InformativeGraph
from deepexplore.maps.gridmap import GridMap
from deepexplore.online.engine import ExplorationEngine
from deepexplore.online.engine_config import EngineConfig
from deepexplore.online.simrobot import SimRobot
from deepexplore.planners import make_planner
from deepexplore.planners.base import Planner
from deepexplore.sensing.belief import FREE
from deepexplore.sensing.frontiers import FrontierMap
from deepexplore.sim.episode import CoverageCurve, EpisodeResult, make_explorer, play_episode
from deepexplore.sim.explorer import Explorer, check_sealed_start, planning_reachable


@dataclass
class EngineView:
    """An engine episode as :func:`deepexplore.viz.render_frame` draws it: the engine's planning
    belief, frontiers and graph, and the robot's path and position in planning cells."""

    belief: np.ndarray
    frontiers: FrontierMap
    graph: InformativeGraph
    trajectory: list[tuple[float, float]]
    position: tuple[float, float]

    @classmethod
    def of(cls, engine: ExplorationEngine, trajectory_m: list[tuple[float, float]]) -> "EngineView":
        f, st = engine.frame, engine.state
        pts = np.asarray(trajectory_m, dtype=np.float64).reshape(-1, 2)
        cells = np.stack([(pts[:, 0] - f.corner[0]) / f.resolution - 0.5,
                          f.shape[0] - (pts[:, 1] - f.corner[1]) / f.resolution - 0.5], axis=1)
        path = [(float(x), float(y)) for x, y in cells]
        return cls(st.belief, st.frontiers, st.graph, path, path[-1])


def run_engine_episode(gridmap: GridMap, planner: str | Planner, config: SimConfig, *,
                       robot_radius: float | None = None, max_decisions: int | None = None,
                       seed: int = 0, on_step: Callable[[EngineView], None] | None = None) -> EpisodeResult:
    """One episode of ``planner`` (a spec, or a planner object) through the engine on
    ``gridmap``; see the module docstring. ``robot_radius`` defaults to the profile's
    (``config.robot_radius``), ``max_decisions`` to ``4 * config.max_steps``. ``on_step``,
    if given, sees the episode after every plan and once more at its end (pictures)."""
    robot_radius = float(config.robot_radius if robot_radius is None else robot_radius)
    res = float(gridmap.resolution)
    sensor_m = config.metres(config.sensor_range) if config.metric else config.sensor_range * res
    # Rays no further apart than half a cell at the sensor's range, as the profile's own lidar
    # (720 rays at 50 cells): a 0.05 m map needs thousands, or far cells fall between rays.
    num_rays = max(config.num_rays, int(math.ceil(2 * math.pi * sensor_m / res / 0.5)))
    robot = SimRobot(gridmap, upsample=1, sensor_range_m=sensor_m, num_rays=num_rays, seed=seed,
                     robot_radius=robot_radius)
    fine_reachable = robot.reachable
    config = config.with_(robot_radius=robot_radius) if config.metric else config
    robot.reachable = planning_reachable(gridmap, config) & robot.free
    spec = planner if isinstance(planner, str) else getattr(planner, "name", type(planner).__name__)
    engine = ExplorationEngine(EngineConfig(planner=spec if isinstance(planner, str) else "nearest",
                                            profile=config.name, robot_radius=robot_radius,
                                            planning_cell=config.planning_cell),
                               planner=None if isinstance(planner, str) else planner)
    cap = 4 * config.max_steps if max_decisions is None else int(max_decisions)
    speed, period = float(config.robot_speed), float(config.replan_period_s)
    planning: list[float] = []
    distance = drive_s = idle_s = 0.0
    trajectory = [robot.pose]
    reason, fallbacks = "max_decisions", 0
    coverage = CoverageCurve()
    coverage.add_point(0.0, robot.explored)
    reachable = int(robot.reachable.sum())
    covered_at: tuple[float, float] | None = None  # (metres, seconds) when the criterion first held
    robot.scan()
    if config.covered(round(robot.explored * reachable), reachable):
        # Covered by the first scan: a map small enough to be seen whole, or a start sealed off
        # from the map (refused, as the simulator refuses it, rather than "100 % success, 0 m").
        check_sealed_start(gridmap, reachable)
    for _ in range(cap):
        # (No scan here: the one above and _drive's, at every point the robot reaches, are all.)
        # The stamp is simulated time, which the engine's progress timeout reads: a robot that
        # stands still (it is at its waypoint) waits one planning period for the next plan. It
        # is the planner's timer (driving and waiting), not the measured planning time, which
        # runs inside the cycle: the engine's timeouts, and so the path, must not depend on how
        # fast the machine that plays the episode is.
        plan = engine.update(robot.grid(), robot.pose, stamp=drive_s + idle_s)
        planning.append(plan.total_s)
        if plan.status != "exploring":
            reason = "done" if plan.status == "done" else f"stuck: {plan.reason}"
            break
        fallbacks += plan.source != "planner"
        if on_step is not None:
            on_step(EngineView.of(engine, trajectory))
        # The engine is asked again at the next node of the planner's path, as the simulator asks
        # on arrival at each node: at the profile's speed an edge takes about one planning period
        # (2 m at 2 m/s against 0.8 s), which is how often the robot's node asks. A rescue or the
        # grid fallback is driven to its end: its path leads through cells the graph is missing.
        driven = _drive(robot, plan.path, plan.waypoint, trajectory, engine.frame.resolution / 2,
                        first_only=plan.source == "planner")
        distance += driven
        drive_s += driven / speed
        explored = robot.explored
        coverage.add_point(distance / res, explored)
        if covered_at is None and config.covered(round(explored * reachable), reachable):
            covered_at = (distance, drive_s + idle_s + sum(planning))
        # The planner runs on a timer, as the ROS node does (one cycle per replan_period_s):
        # a plan reached sooner waits for the next cycle. The engine's progress and arrival rules
        # count seconds; without the wait a robot shuttling between two nearby nodes would make
        # hundreds of decisions before they fired. (Replanning before the waypoint is reached, as
        # the node's timer would while the robot drives, loops without an oscillation guard.)
        idle_s += max(0.0, period - driven / speed)
    if on_step is not None and engine.state is not None:
        on_step(EngineView.of(engine, trajectory))
    think_s = float(sum(planning))
    explored = robot.explored
    known = robot.belief == FREE
    known_reachable = int((known & robot.reachable).sum())
    explored_disc = float((known & fine_reachable).sum() / max(1, fine_reachable.sum()))
    guard = getattr(engine.planner, "guard_fired", None)
    # The engine decides on every update; the last one (done or stuck) is counted too, as the
    # simulator's loops count the decision that found nothing left.
    makespan_s = drive_s + idle_s + think_s
    # One definition of done for every loop (SimConfig.covered): the distance and time are those
    # at which the coverage criterion first held; the robot drives on until the engine itself says
    # done (it cannot know the criterion), which robot_done_m / robot_done_s report.
    at_m, at_s = covered_at if covered_at is not None else (distance, makespan_s)
    return EpisodeResult(
        map=gridmap.name, planner=spec, motion="continuous", distance_m=at_m, distance_cells=at_m / res,
        explored=explored, explored_m2=known_reachable * robot.resolution ** 2,
        success=covered_at is not None, end_reason=reason, decisions=len(planning), planning_s=planning,
        trajectory=trajectory, coverage=coverage.finish_at(distance / res, explored), makespan_s=at_s,
        robot_done_m=distance, robot_done_s=makespan_s, drive_s=drive_s, think_s=think_s,
        planner_guard_fired=None if guard is None else int(guard), rescues=int(engine.stats["rescue"]),
        fallback_decisions=fallbacks, gap_anchors=int(engine.stats["gap anchors"]), explored_disc=explored_disc,
        loop="engine")

def run_episode(gridmap: GridMap, planner: Planner, config: SimConfig, motion: str | None = None, *,
                max_steps: int | None = None, sim: Explorer | None = None,
                on_step: Callable | None = None) -> EpisodeResult:
    """One episode of ``planner`` on ``gridmap`` in ``motion``: the entry point that the benchmark,
    ``explore``, DAgger's rollouts and training's evaluation share, so that they play the same
    episodes.

    ``motion`` defaults to the profile's default (:func:`deepexplore.config.default_motion`: the
    robot engine on metric maps, what a robot runs; the pixel profile's own motion on Dungeon
    maps). ``"engine"``: :func:`run_engine_episode`, at most ``4 * max_steps`` decisions where
    ``max_steps`` is given; it refuses a planner that reads the ground truth, which a robot has
    not. ``"discrete"`` / ``"continuous"``: the simulator's loop
    (:func:`deepexplore.sim.episode.play_episode`) on ``sim`` (built here unless given, e.g. to
    draw it), with the nearest-frontier planner behind the continuous loop's oscillation guard.
    ``on_step`` sees an :class:`EngineView` (engine) or the simulator after each decision.
    """
    motion = default_motion(config) if motion is None else motion
    if motion == ENGINE_MOTION:
        if getattr(planner, "privileged", False):
            raise ValueError(f"planner {getattr(planner, 'name', planner)!r} reads the ground truth, which the "
                             "robot engine has not: use a belief-only planner, or --motion continuous "
                             "(the simulator)")
        cap = None if max_steps is None else 4 * int(max_steps)
        return run_engine_episode(gridmap, planner, config, max_decisions=cap, on_step=on_step)
    sim = make_explorer(gridmap, config, check_motion(motion)) if sim is None else sim
    return play_episode(sim, planner, fallback=make_planner("nearest"), max_steps=max_steps, on_step=on_step)


def _drive(robot: SimRobot, path: list[tuple[float, float]], waypoint: tuple[float, float],
           trajectory: list[tuple[float, float]], tolerance: float, first_only: bool = False) -> float:
    """Drive along ``path`` to ``waypoint`` (straight to it when the path does not hold it), or
    only to its first point (``first_only``), scanning at each point; the metres driven."""
    points = list(path[1:]) if path else []
    hit = [i for i, p in enumerate(points) if math.dist(p, waypoint) < 1e-6]
    points = points[: hit[0] + 1] if hit else [waypoint]
    if first_only:
        points = points[:1]
    start = robot.distance_m
    for p in points:
        if math.dist(p, robot.pose) < 1e-9:
            continue
        robot.move_to(_free_near(robot, p, tolerance))
        robot.scan()
        trajectory.append(robot.pose)
    return robot.distance_m - start


def _free_near(robot: SimRobot, xy: tuple[float, float], tolerance: float) -> tuple[float, float]:
    """``xy``, or the nearest free cell of the robot's map within ``tolerance`` metres
    of it (a free planning cell may hold unknown fine cells, and its centre may be one that is
    an obstacle, a chair leg, say: the robot's navigation stops beside it)."""
    h, w = robot.free.shape
    r = robot.resolution
    col = math.floor((xy[0] - robot.origin[0]) / r)
    row = h - 1 - math.floor((xy[1] - robot.origin[1]) / r)
    if 0 <= row < h and 0 <= col < w and robot.free[row, col]:
        return xy
    n = int(math.ceil(tolerance / r))
    r0, r1, c0, c1 = max(0, row - n), min(h, row + n + 1), max(0, col - n), min(w, col + n + 1)
    rows, cols = np.nonzero(robot.free[r0:r1, c0:c1])
    if len(rows) == 0:
        return xy  # move_to says why
    d2 = (rows + r0 - row) ** 2 + (cols + c0 - col) ** 2
    i = int(np.argmin(d2))
    return (robot.origin[0] + (cols[i] + c0 + 0.5) * r, robot.origin[1] + (h - rows[i] - r0 - 0.5) * r)

