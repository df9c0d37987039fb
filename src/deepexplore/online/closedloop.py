"""Benchmark episodes through the robot engine: what a robot runs, on a simulated robot.

:func:`run_engine_episode` plays one exploration as a robot running
:class:`~deepexplore.online.ExplorationEngine` would: a :class:`SimRobot` at the map's own
resolution scans with the profile's lidar and publishes its belief as an OccupancyGrid; the
engine plans from that grid and the pose alone (no ground truth); the robot drives the plan's
path up to the waypoint, scanning at every point of it, and the loop goes on until the engine
says ``done`` or ``stuck``. ``deepexplore benchmark --through-engine`` runs its episodes so,
for the planners a robot can run (nearest, utility, hierarchical, drl).

Metres and seconds: distance is the length of the driven polylines, the makespan that
distance at the profile's ``robot_speed`` plus the engine's planning time plus one
``replan_period_s`` for each plan the robot did not move on (the engine's clock, which its
progress timeout and goal blacklist read, is this simulated time); explored % is of
the area a disc of ``robot_radius`` can reach (:meth:`SimRobot.reachable`). It differs from
the simulator's own continuous episode (``sim.episode``) in what a robot stack differs in:
the robot goes to each waypoint before it asks again (a planning rate tied to arrival), and
the engine decides done on the belief (no frontier left it can reach), not on the ground truth.
"""

from __future__ import annotations

import math

from deepexplore.config import SimConfig
from deepexplore.maps.gridmap import GridMap
from deepexplore.online.engine import EngineConfig, ExplorationEngine
from deepexplore.online.simrobot import SimRobot
from deepexplore.planners.base import Planner
from deepexplore.sim.episode import EpisodeResult


def run_engine_episode(gridmap: GridMap, planner: str | Planner, config: SimConfig, *, robot_radius: float = 0.2,
                       max_decisions: int | None = None, seed: int = 0) -> EpisodeResult:
    """One episode of ``planner`` (a spec, or a planner object) through the engine on
    ``gridmap``; see the module docstring. ``max_decisions`` defaults to ``4 * config.max_steps``."""
    res = float(gridmap.resolution) if gridmap.resolution != 1.0 else 1.0
    sensor_m = config.metres(config.sensor_range) if config.resolution != 1.0 else config.sensor_range * res
    robot = SimRobot(gridmap, upsample=1, sensor_range_m=sensor_m, num_rays=config.num_rays, seed=seed,
                     robot_radius=robot_radius)
    spec = planner if isinstance(planner, str) else getattr(planner, "name", type(planner).__name__)
    engine = ExplorationEngine(EngineConfig(planner=spec if isinstance(planner, str) else "nearest",
                                            profile=config.name, robot_radius=robot_radius),
                               planner=None if isinstance(planner, str) else planner)
    cap = 4 * config.max_steps if max_decisions is None else int(max_decisions)
    speed, period = float(config.robot_speed), float(config.replan_period_s)
    planning: list[float] = []
    distance = drive_s = idle_s = 0.0
    trajectory = [robot.pose]
    reason, fallbacks = "max_decisions", 0
    for _ in range(cap):
        robot.scan()
        # The stamp is simulated time, which the engine's progress timeout reads: a robot that
        # stands still (it is at its waypoint) waits one planning period for the next plan.
        plan = engine.update(robot.grid(), robot.pose, stamp=drive_s + idle_s + sum(planning))
        planning.append(plan.total_s)
        if plan.status != "exploring":
            reason = "done" if plan.status == "done" else f"stuck: {plan.reason}"
            break
        fallbacks += plan.source == "fallback"
        driven = _drive(robot, plan.path, plan.waypoint, trajectory)
        distance += driven
        drive_s += driven / speed
        if driven < 1e-9:
            idle_s += period
    think_s = float(sum(planning))
    explored = robot.explored
    return EpisodeResult(
        map=gridmap.name, planner=spec, motion="continuous", distance_m=distance, distance_cells=distance / res,
        explored=explored, explored_m2=explored * float(robot.reachable.sum()) * robot.resolution ** 2,
        success=reason == "done" and explored >= (config.done_explored_ratio or 0.99),
        end_reason=reason, decisions=len(planning), planning_s=planning, trajectory=trajectory,
        makespan_s=drive_s + idle_s + think_s, drive_s=drive_s, think_s=think_s, waypoint_changes=0, guard_fired=0,
        planner_guard_fired=0, reroutes=0, escapes=0, rescues=fallbacks)


def _drive(robot: SimRobot, path: list[tuple[float, float]], waypoint: tuple[float, float],
           trajectory: list[tuple[float, float]]) -> float:
    """Drive along ``path`` to ``waypoint`` (straight to it when the path does not hold it),
    scanning at each point; the metres driven."""
    points = list(path[1:]) if path else []
    hit = [i for i, p in enumerate(points) if math.dist(p, waypoint) < 1e-6]
    points = points[: hit[0] + 1] if hit else [waypoint]
    start = robot.distance_m
    for p in points:
        if math.dist(p, robot.pose) < 1e-9:
            continue
        robot.move_to(p)
        robot.scan()
        trajectory.append(robot.pose)
    return robot.distance_m - start

