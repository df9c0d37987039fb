"""The episode loops: one planner explores one map, in the profile's motion, and the result.

This module is the one place where an episode is run. ``deepexplore explore``, the benchmark
and training's evaluation all call :func:`make_explorer` and :func:`play_episode`, so they
play the same episodes:

- **discrete** (:func:`run_discrete_episode`, the paper's training semantics): the robot
  teleports along one graph edge per decision and the planner is asked again on arrival;
- **continuous** (:func:`run_continuous_episode`, the large profile): the robot drives at the
  profile's speed and the planner is asked every ``replan_period_s`` of simulated time,
  wherever the robot is (see :mod:`deepexplore.sim.continuous` for the motion itself).

Both return one :class:`EpisodeResult`, always in metres and seconds, with the cells and
steps that the small profile reports beside them and the continuous-only metrics left None
in discrete episodes. Both keep the episode's :class:`CoverageCurve` (the explored share
against the distance driven), which the benchmark draws (``--coverage``).

Planners never import this module. The continuous loop's oscillation guard needs a planner
to hand control to; the caller passes it in (``fallback``, the nearest-frontier planner
everywhere in the package), so that the simulator does not depend on the planners.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Literal, Protocol

import numpy as np

from deepexplore.config import SimConfig, check_motion
from deepexplore.graph.lattice import lattice_axes
from deepexplore.maps.gridmap import GridMap
from deepexplore.sim.continuous import ContinuousExplorer
from deepexplore.sim.explorer import Explorer
from deepexplore.sim.stepper import Stepper, decide

__all__ = ["CoverageCurve", "EpisodeResult", "GoalPlanner", "OscillationGuard", "make_explorer", "play_episode",
           "run_continuous_episode", "run_discrete_episode"]

Motion = Literal["discrete", "continuous"]


class CoverageCurve:
    """The explored share of the reachable free area against the distance driven, in cells.

    A point is kept where the share has grown by at least ``step`` since the last kept one, so
    a large-profile episode (thousands of replanning ticks) keeps a few hundred points; the
    start and the end are always kept. Two planners of equal path length can differ here: one
    that sees most of the map early and then drives far for the pockets it left has the
    higher curve and the longer tail.
    """

    def __init__(self, step: float = 0.005):
        self.step = step
        self.points: list[tuple[float, float]] = []

    def add(self, sim: Explorer) -> None:
        """Note the simulator's state after a scan (reset, a move, a drive)."""
        self.add_point(sim.travel_distance, sim.explored_ratio)

    def add_point(self, distance_cells: float, explored: float) -> None:
        """Note a state of any loop: the distance driven (cells) and the explored share."""
        if not self.points or explored - self.points[-1][1] >= self.step:
            self.points.append((float(distance_cells), float(explored)))

    def finish(self, sim: Explorer) -> list[tuple[float, float]]:
        """The curve with the episode's last state as its end point."""
        return self.finish_at(sim.travel_distance, sim.explored_ratio)

    def finish_at(self, distance_cells: float, explored: float) -> list[tuple[float, float]]:
        """The curve with (``distance_cells``, ``explored``) as its end point."""
        end = (float(distance_cells), float(explored))
        if not self.points or self.points[-1] != end:
            self.points.append(end)
        return self.points


class GoalPlanner(Protocol):
    """A planner that says which node its last decision headed for (the guard's fallback)."""

    name: str

    def reset(self, sim: Explorer) -> None: ...

    def plan(self, sim: Explorer) -> int | None: ...

    def goal_node(self, sim: Explorer) -> int | None: ...


@dataclass
class EpisodeResult:
    """What one episode did, in metres and seconds (pixels where the map has 1-unit cells).

    ``steps`` (edges driven, one per decision) is the small profile's count and is None in
    continuous episodes, which count ``decisions`` (replanning ticks) instead; the fields after
    ``trajectory`` are continuous-only and None in discrete episodes.
    """

    map: str
    planner: str
    motion: Motion
    distance_m: float
    distance_cells: float
    explored: float  # ratio of the reachable free space known
    explored_m2: float
    success: bool
    end_reason: str  # "done", "no_target", "max_steps" (discrete), "max_time" / "max_decisions"
    decisions: int
    steps: int | None = None
    planning_s: list[float] = field(repr=False, default_factory=list)  # one per decision
    setup_s: float = 0.0  # planner.reset (the oracle plans its whole tour there)
    trajectory: list[tuple[float, float]] = field(repr=False, default_factory=list)
    # (distance driven in cells, explored share) pairs, see CoverageCurve.
    coverage: list[tuple[float, float]] = field(repr=False, default_factory=list)
    makespan_s: float | None = None  # driving + idle + planning
    drive_s: float | None = None
    think_s: float | None = None
    waypoint_changes: int | None = None  # decisions that changed the waypoint before it was reached
    guard_fired: int | None = None  # the loop's two-waypoint oscillation guard
    planner_guard_fired: int | None = None  # the planner's own loop guard, where it has one (drl)
    reroutes: int | None = None  # see ContinuousExplorer.reroutes
    escapes: int | None = None  # routes over reversed edges out of a one-way region
    # Times the loop laid anchor nodes to a frontier because the planner found nothing on its
    # graph while one was still reachable on the grid (graph/anchors.py: Explorer.anchor_frontier,
    # the engine's rescue).
    rescues: int = 0
    # Decisions whose waypoint did not come from the planner: the rescue's, the oscillation
    # guard's fallback planner, an escape, the engine's grid fallback. None where not counted.
    fallback_decisions: int | None = None
    # Anchor nodes laid through doors and passages the lattice missed (Explorer.join_gaps).
    gap_anchors: int | None = None
    # Metric profiles: the known share of what a disc of the robot's radius can reach on the
    # map's own cells, beside ``explored`` (of the planning grid's reachable area).
    explored_disc: float | None = None
    # Which loop played it: "simulator" (this module) or "engine" (online.closedloop).
    loop: str = "simulator"
    # Engine loop: ``distance_m`` and ``makespan_s`` are at the coverage criterion, as in every
    # loop; the robot drives on until the engine itself says done (a robot cannot know the
    # criterion), and these are the metres and seconds to that stop. None in the simulator.
    robot_done_m: float | None = None
    robot_done_s: float | None = None

    @property
    def continuous(self) -> bool:
        return self.motion == "continuous"

    @property
    def planning_s_median(self) -> float:
        return float(np.median(self.planning_s)) if self.planning_s else 0.0

    @property
    def planning_s_p95(self) -> float:
        return float(np.percentile(self.planning_s, 95)) if self.planning_s else 0.0

    @property
    def efficiency_per_m(self) -> float:
        """m^2 explored per metre travelled (Table II)."""
        return self.explored_m2 / self.distance_m if self.distance_m > 0 else 0.0

    @property
    def efficiency_per_s(self) -> float:
        """m^2 explored per second of makespan (Table II)."""
        return self.explored_m2 / self.makespan_s if self.makespan_s else 0.0

    def _coverage_record(self, unit: float) -> dict:
        """``coverage`` in the record's distance unit (cells discrete, metres continuous)."""
        if not self.coverage:
            return {}
        return {"coverage": [[round(d * unit, 2), round(e, 5)] for d, e in self.coverage]}

    def record(self) -> dict:
        """The benchmark's flat record: Table I's columns (distance in cells) for a discrete
        episode, Table II's (metres, seconds) for a continuous one."""
        ms_median, ms_p95 = 1e3 * self.planning_s_median, 1e3 * self.planning_s_p95
        if not self.continuous:
            return {"map": self.map, "planner": self.planner, "distance": round(self.distance_cells, 2),
                    "steps": self.steps, "explored": round(self.explored, 5), "success": self.success,
                    "planning_ms_median": round(ms_median, 4), "planning_ms_p95": round(ms_p95, 4),
                    "setup_ms": round(1e3 * self.setup_s, 2), "end_reason": self.end_reason,
                    "rescues": self.rescues, **self._decision_record(), **self._coverage_record(1.0)}
        return {
            "map": self.map, "planner": self.planner, "distance_m": round(self.distance_m, 2),
            "makespan_s": round(self.makespan_s, 2), "explored_m2": round(self.explored_m2, 1),
            "explored": round(self.explored, 5), "success": self.success,
            "m2_per_m": round(self.efficiency_per_m, 3), "m2_per_s": round(self.efficiency_per_s, 3),
            "planning_ms_median": round(ms_median, 3), "planning_ms_p95": round(ms_p95, 3),
            "replans": self.decisions, "waypoint_changes": self.waypoint_changes,
            "guard_fired": self.guard_fired, "planner_guard_fired": self.planner_guard_fired,
            "reroutes": self.reroutes, "escapes": self.escapes, "end_reason": self.end_reason,
            "rescues": self.rescues, **self._decision_record(),
            **self._coverage_record(self.distance_m / max(self.distance_cells, 1e-12)),
        }

    def _decision_record(self) -> dict:
        """The fields every record has: who made the decisions, and the loop."""
        out = {"decisions": self.decisions, "fallback_decisions": self.fallback_decisions,
               "gap_anchors": self.gap_anchors, "loop": self.loop}
        if self.explored_disc is not None:
            out["explored_disc"] = round(self.explored_disc, 5)
        if self.robot_done_m is not None:
            out["robot_done_m"] = round(self.robot_done_m, 2)
            out["robot_done_s"] = round(self.robot_done_s, 2)
        return out


def make_explorer(gridmap: GridMap, config: SimConfig, motion: str | None = None) -> Explorer:
    """The simulator for ``motion`` (default: ``config.motion``): an ``Explorer`` that decides
    on arrival at each node, or a ``ContinuousExplorer`` that drives and replans on a clock."""
    motion = config.motion if motion is None else check_motion(motion)
    return ContinuousExplorer(gridmap, config) if motion == "continuous" else Explorer(gridmap, config)


def play_episode(sim: Explorer, planner, *, fallback: GoalPlanner, max_steps: int | None = None,
                 on_step: Callable[[Explorer], None] | None = None) -> EpisodeResult:
    """One episode of ``planner`` in ``sim``'s motion (build ``sim`` with :func:`make_explorer`).

    An ``Explorer``: :func:`run_discrete_episode`, at most ``max_steps`` decisions. A
    ``ContinuousExplorer``: :func:`run_continuous_episode`, ``max_steps`` edges' worth of
    driving time, with ``fallback`` behind the oscillation guard. Both default to
    ``config.max_steps``; ``on_step(sim)`` is called after each decision (discrete) or
    replanning tick (continuous).
    """
    if isinstance(sim, ContinuousExplorer):
        return run_continuous_episode(sim, planner, fallback=fallback, max_steps=max_steps, on_step=on_step)
    return run_discrete_episode(sim, planner, max_steps, on_step=on_step)


def _planner_name(planner) -> str:
    return getattr(planner, "name", type(planner).__name__)


# ------------------------------------------------------------------------------ discrete
def run_discrete_episode(sim: Explorer, planner, max_steps: int | None = None,
                         on_step: Callable[[Explorer], None] | None = None) -> EpisodeResult:
    """Explore until done, until the planner gives up, or for ``max_steps`` decisions.

    Planning time covers the planner's decision and the simulator's graph/frontier update
    that the decision needs (the scan-and-update on arrival), i.e. the cost of one decision.
    """
    sim.reset()
    t_setup = time.perf_counter()
    planner.reset(sim)
    setup_s = time.perf_counter() - t_setup
    stepper = Stepper(sim, planner, max_steps)
    coverage = CoverageCurve()
    coverage.add(sim)
    times: list[float] = []
    update_s = 0.0
    while stepper.end_reason() is None:
        t0 = time.perf_counter()
        target = stepper.choose()
        times.append(time.perf_counter() - t0 + update_s)
        if target is None:
            break
        t1 = time.perf_counter()
        stepper.advance(target)
        update_s = time.perf_counter() - t1
        coverage.add(sim)
        if on_step is not None:
            on_step(sim)
    reason = stepper.end_reason()
    m = sim.cell_size_m
    return EpisodeResult(
        map=sim.map.name, planner=_planner_name(planner), motion="discrete",
        distance_m=sim.travel_distance * m, distance_cells=sim.travel_distance, explored=sim.explored_ratio,
        explored_m2=sim.known_reachable * m * m, success=sim.done, end_reason=reason, decisions=stepper.decisions,
        steps=sim.steps, planning_s=times, setup_s=setup_s, trajectory=list(sim.trajectory),
        coverage=coverage.finish(sim), rescues=sim.anchor_rescues, fallback_decisions=stepper.fallback_decisions,
        gap_anchors=sim.gap_anchors, explored_disc=sim.explored_disc,
    )


# ------------------------------------------------------------------------------ continuous
class OscillationGuard:
    """Breaks A, B, A, B waypoint cycles of the planner in continuous motion.

    The planner's distinct waypoints since the robot last reached one are kept; when the last
    four read A, B, A, B within ``window`` decisions, the guard fires (counted in ``fired``)
    and the robot drives to the fallback planner's goal without asking the planner until it
    gets there or that node has nothing left to see. ``window`` 0 disables it.
    """

    def __init__(self, fallback: GoalPlanner, window: int = 8):
        self.fallback = fallback
        self.window = window
        self.fired = 0
        self.changes = 0  # decisions that changed the waypoint before it was reached
        self._history: list[tuple[int, int]] = []  # (decision index, planner waypoint)
        self._key: int | None = None  # graph key of the fallback node being driven to

    def fallback_target(self, sim: Explorer) -> int | None:
        """The fallback planner's goal from here (the nearest frontier node), or None."""
        self.fallback.plan(sim)
        goal = self.fallback.goal_node(sim)
        return None if goal is None else int(goal)

    def held_target(self, sim: ContinuousExplorer) -> int | None:
        """The fallback node the guard is driving to, while it still has something to see."""
        if self._key is None:
            return None
        g = sim.graph
        idx = int(g.index_of_key[self._key])
        if idx == sim.current and sim.at_node or not (g.utility[idx] > 0 or g.visible_frontiers[idx] > 0):
            self._key = None
            return None
        return idx

    def filter(self, sim: ContinuousExplorer, waypoint: int, decision: int) -> int:
        """The waypoint to drive to after the planner chose ``waypoint`` at ``decision``."""
        h = self._history
        if h and h[-1][1] == waypoint:
            return waypoint
        if sim.waypoint is not None and waypoint != sim.waypoint:
            self.changes += 1
        h.append((decision, waypoint))
        last = h[-4:]
        cycling = (len(last) == 4 and last[0][1] == last[2][1] and last[1][1] == last[3][1]
                   and last[0][1] != last[1][1] and last[3][0] - last[0][0] <= self.window)
        if not cycling:
            return waypoint
        self.fired += 1
        h.clear()
        fb = self.fallback_target(sim)
        if fb is None:
            return waypoint
        self._key = int(sim.graph.keys[fb])
        return fb

    def arrived(self, sim: ContinuousExplorer) -> None:
        """The robot reached its waypoint: the cycle history starts again."""
        self._history.clear()
        if self._key is not None and sim.current == int(sim.graph.index_of_key[self._key]):
            self._key = None


def _edge_seconds(config: SimConfig, shape: tuple[int, int]) -> float:
    if config.node_spacing is not None:
        spacing = float(config.node_spacing)
    else:
        xs, _ = lattice_axes(shape, config)
        spacing = float(np.diff(xs).mean()) if len(xs) > 1 else 1.0
    return spacing / config.speed_cells


def _choose_target(sim: ContinuousExplorer, planner, guard: OscillationGuard,
                   decision: int) -> tuple[int | None, bool]:
    """(node to drive to now, whether the planner chose it): the guard's held fallback, else
    the episode core's decision path (:func:`~deepexplore.sim.stepper.decide`: the planner;
    at a node, the rescue's anchors and the planner again, then the anchored node), the
    planner's waypoint passing the guard; between nodes, where no anchor is laid, the
    fallback's goal when the planner has none."""
    target = guard.held_target(sim)
    if target is not None:
        return target, False

    def rescue() -> int | None:
        node = sim.anchor_frontier() if sim.at_node else None
        return None if node is None or node == sim.current else node

    choice, source = decide(lambda: planner.plan(sim), rescue)
    if source == "rescue":
        return int(choice), False
    if source == "none":
        return guard.fallback_target(sim), False
    fired = guard.fired
    target = guard.filter(sim, int(choice), decision)
    return target, guard.fired == fired


def _route_to(sim: ContinuousExplorer, target: int | None, guard: OscillationGuard):
    """(route, target): the route to ``target``, or to the fallback's goal when it is out of
    reach; (None, target) when neither can be reached."""
    route = None if target is None else sim.route_from_pose(target)
    if route is None and target is not None:
        target = guard.fallback_target(sim)
        route = None if target is None else sim.route_from_pose(target)
    return route, target


def run_continuous_episode(sim: ContinuousExplorer, planner, *, fallback: GoalPlanner,
                           max_time_s: float | None = None, guard_window: int = 8,
                           max_decisions: int | None = None, max_steps: int | None = None,
                           on_step: Callable[[Explorer], None] | None = None) -> EpisodeResult:
    """Explore with continuous motion until done, until nothing is left, or for ``max_time_s``.

    ``max_time_s`` (simulated seconds, planning included) defaults to ``max_steps`` (default
    ``config.max_steps``) edges' worth of driving. ``max_decisions`` optionally caps the number
    of decisions. ``guard_window`` is the :class:`OscillationGuard`'s window in decisions (0
    disables it); ``fallback`` is the planner it hands control to. ``on_step(sim)``, if given,
    is called after every replanning tick's drive (e.g. to draw a frame).

    Time: each decision (planner call, routing, guard) is timed with the wall clock, and that
    time plus the sensing updates done since the previous decision is added to the simulated
    clock while the robot stands still, as a real robot that stops to think. The planner is
    asked every ``replan_period_s`` of driving and at once when the robot reaches its
    waypoint; a planner that answers "stay" idles the robot until the next tick.
    """
    cfg = sim.config
    if max_time_s is None:
        max_time_s = (cfg.max_steps if max_steps is None else max_steps) * _edge_seconds(cfg, sim.map.shape)
    speed, period = cfg.speed_cells, cfg.replan_period_s
    sim.reset()
    planner.reset(sim)
    fallback.reset(sim)
    guard = OscillationGuard(fallback, guard_window)
    coverage = CoverageCurve()
    coverage.add(sim)
    planning: list[float] = []
    escapes = fallbacks = 0
    reason = "done"
    while not sim.done:
        if sim.clock >= max_time_s:
            reason = "max_time"
            break
        if max_decisions is not None and len(planning) >= max_decisions:
            reason = "max_decisions"
            break
        # An escape route (edges driven backwards, see ``escape_route``) is followed to its end
        # without asking the planner: it routes on the directed graph and would pull the robot
        # straight back into the one-way region it is leaving.
        if not (sim.route_reversible and sim.route):
            t0 = time.perf_counter()
            chosen, by_planner = _choose_target(sim, planner, guard, len(planning))
            route, target = _route_to(sim, chosen, guard)
            think = time.perf_counter() - t0 + sim.sense_s
            sim.sense_s = 0.0
            planning.append(think)
            sim.clock += think
            sim.think_time += think
            escaping = False
            if route is None and sim.at_node:
                # Nothing reachable on the directed graph: leave along reversed edges if that helps.
                route = sim.escape_route()
                if route is not None:
                    escapes += 1
                    escaping = True
                    target = route[-1]
            if route is None and sim.at_node:
                target = sim.anchor_frontier()
                route = None if target is None else sim.route_from_pose(target)
            if route is None:
                if sim.at_node:
                    reason = "no_target"
                    break
                route = [sim.edge.b if sim.forward else sim.edge.a]  # finish the edge, then ask again
                target = route[-1]
            fallbacks += not by_planner or escaping or target != chosen
            sim.waypoint = target
            sim.set_route(route, reversible=escaping)
        # ---------------------------------------------------------------- drive
        budget = min(period, max(0.0, max_time_s - sim.clock)) * speed
        if budget < 1e-9:
            sim.clock = max(sim.clock, max_time_s)  # out of time (only planning time was left)
            continue
        driven, arrived = sim.drive(budget)
        coverage.add(sim)
        dt = driven / speed
        sim.clock += dt
        sim.drive_time += dt
        if arrived:
            guard.arrived(sim)
            sim.waypoint = None
            if driven == 0.0:
                # "Stay": nothing to drive to; wait for the next tick.
                idle = min(period, max(0.0, max_time_s - sim.clock))
                sim.clock += max(idle, 1e-6)
                sim.idle_time += idle
        if on_step is not None:
            on_step(sim)

    return EpisodeResult(
        map=sim.map.name, planner=_planner_name(planner), motion="continuous",
        distance_m=cfg.metres(sim.travel_distance), distance_cells=sim.travel_distance,
        explored=sim.explored_ratio, explored_m2=sim.known_reachable * cfg.resolution ** 2, success=sim.done,
        end_reason=reason, decisions=len(planning), planning_s=planning, trajectory=list(sim.trajectory),
        coverage=coverage.finish(sim), makespan_s=sim.clock, drive_s=sim.drive_time, think_s=sim.think_time,
        waypoint_changes=guard.changes, guard_fired=guard.fired,
        planner_guard_fired=int(getattr(planner, "guard_fired", 0)), reroutes=sim.reroutes, escapes=escapes,
        rescues=sim.anchor_rescues, fallback_decisions=fallbacks, gap_anchors=sim.gap_anchors,
        explored_disc=sim.explored_disc,
    )
