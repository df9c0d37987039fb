"""Continuous motion (issue 4, item 4): driving, scanning on the way, replanning, the guard."""

from __future__ import annotations

import numpy as np
import pytest

from deepexplore.config import PROFILES, SMALL
from deepexplore.maps import generate_dungeon, load_map
from deepexplore.planners.nearest import NearestFrontierPlanner
from deepexplore.planners.utility import UtilityFrontierPlanner
from deepexplore.sensing.belief import FREE, OCCUPIED
from deepexplore.sensing.raycast import segment_clear
from deepexplore.sim.continuous import ContinuousExplorer, bresenham_cells
from deepexplore.sim.episode import make_explorer, play_episode, run_continuous_episode, run_discrete_episode

LARGE = PROFILES["large"]
# A small Dungeon with a spaced lattice (the large profile's style of graph) and a fast robot.
SPACED = SMALL.with_(node_spacing=8.0, k_neighbors=9, robot_speed=10.0)


def small_map():
    return generate_dungeon(3, width=320, height=240, block=16, room_count=(3, 4))


@pytest.fixture(scope="module")
def office_run():
    sim = ContinuousExplorer(load_map("office:0"), LARGE)
    res = run_continuous_episode(sim, NearestFrontierPlanner(), fallback=NearestFrontierPlanner(), max_time_s=60.0)
    return sim, res


@pytest.fixture(scope="module")
def small_run():
    sim = ContinuousExplorer(small_map(), SPACED)
    res = run_continuous_episode(sim, NearestFrontierPlanner(), fallback=NearestFrontierPlanner())
    return sim, res


def check_motions(sim: ContinuousExplorer) -> int:
    """Replay every logged motion: its edge is free in the ground truth and in the belief the
    robot had when it set off (rebuilt from the reveal stamps), and every trajectory point of
    the motion lies on that edge. Returns the number of motions checked."""
    truth = np.where(sim.map.free, FREE, OCCUPIED).astype(sim.belief.dtype)
    log = sim.motion_log
    traj = np.asarray(sim.trajectory, dtype=float)
    assert log, "the robot never moved"
    for k, (_, _, ax, ay, bx, by, scans, _, t0) in enumerate(log):
        then = sim.belief_at(scans)
        assert segment_clear(then, ax, ay, bx, by), f"motion {k} not known free when taken"
        assert segment_clear(truth, ax, ay, bx, by), f"motion {k} crosses an obstacle"
        for x, y in bresenham_cells((int(ax), int(ay)), (int(bx), int(by))):
            assert then[y, x] == FREE and sim.map.free[y, x]
        t1 = log[k + 1][8] if k + 1 < len(log) else len(traj) - 1
        a, b = np.array([ax, ay]), np.array([bx, by])
        ab = b - a
        for p in traj[t0:t1 + 1]:
            ap = p - a
            cross = ab[0] * ap[1] - ab[1] * ap[0]
            t = float(ap @ ab) / float(ab @ ab)
            assert abs(cross) < 1e-6 * np.hypot(*ab) and -1e-9 <= t <= 1 + 1e-9, (k, p, a, b)
    # The trajectory is continuous: no point jumps further than one cell's diagonal... except
    # where the robot crossed a cell boundary between two points (never more than one edge).
    steps = np.hypot(*np.diff(traj, axis=0).T)
    assert steps.max() <= max(float(sim.config.node_spacing or 1) * 1.5, 1.5)
    return len(log)


def test_office_makes_progress_and_is_collision_free(office_run):
    sim, res = office_run
    assert res.end_reason == "max_time"
    assert res.explored > 0.08  # 60 s of driving on a 130 m x 100 m floor
    assert res.distance_m > 60.0  # metres: most of the 60 s is spent driving at 2 m/s
    assert check_motions(sim) > 20
    # at least one scan per cell entered: scans >= cells driven / sqrt(2)
    assert sim.scans >= sim.travel_distance / np.sqrt(2)


def test_small_map_completes_and_is_collision_free(small_run):
    sim, res = small_run
    assert res.success and res.end_reason == "done"
    assert check_motions(sim) > 3


@pytest.mark.parametrize("which", ["office", "small"])
def test_metrics_consistent(which, office_run, small_run):
    sim, res = office_run if which == "office" else small_run
    cfg = sim.config
    speed_m = cfg.robot_speed
    assert res.makespan_s >= res.distance_m / speed_m - 1e-9
    assert res.makespan_s == pytest.approx(res.drive_s + res.think_s + sim.idle_time, rel=1e-9)
    assert res.drive_s == pytest.approx(res.distance_m / speed_m, rel=1e-6)
    assert res.think_s == pytest.approx(sum(res.planning_s), rel=1e-9)
    assert res.distance_m == pytest.approx(cfg.metres(sim.travel_distance))
    assert res.explored_m2 == pytest.approx(sim.known_reachable * cfg.resolution ** 2)
    assert res.efficiency_per_m == pytest.approx(res.explored_m2 / res.distance_m)
    assert res.efficiency_per_s == pytest.approx(res.explored_m2 / res.makespan_s)
    assert len(res.planning_s) == res.decisions > 0
    assert res.planning_s_median <= res.planning_s_p95
    assert res.trajectory[0] == (float(sim.map.start[0]), float(sim.map.start[1]))
    # decisions are at most one replan period of driving apart
    assert res.decisions >= res.drive_s / cfg.replan_period_s - 1
    rec = res.record()
    assert rec["success"] == res.success and rec["replans"] == res.decisions


class TrapPlanner:
    """Alternates every replan between two far nodes on opposite sides of the start."""

    name = "trap"

    def reset(self, sim):
        self.pair = None
        self.calls = 0

    def plan(self, sim):
        g = sim.graph
        if self.pair is None:
            dist, _ = g.shortest_paths(sim.current)
            ok = np.nonzero(np.isfinite(dist[: g.n]))[0]
            x = g.coords[ok, 0]
            self.pair = (int(ok[np.argmin(x)]), int(ok[np.argmax(x)]))
        self.calls += 1
        return self.pair[self.calls % 2]


def test_oscillation_guard_fires_and_episode_progresses():
    sim = ContinuousExplorer(small_map(), SPACED)
    res = run_continuous_episode(sim, TrapPlanner(), fallback=NearestFrontierPlanner(), max_time_s=40.0)
    assert res.guard_fired >= 1
    assert res.waypoint_changes >= 3
    assert res.explored > 0.5, res.record()
    check_motions(sim)
    # Control: the same trap with the guard off wastes the time shuttling between the two.
    off = run_continuous_episode(ContinuousExplorer(small_map(), SPACED), TrapPlanner(),
                                 fallback=NearestFrontierPlanner(), max_time_s=40.0, guard_window=0)
    assert off.guard_fired == 0
    assert off.explored < res.explored - 0.1, (off.record(), res.record())


def test_guard_quiet_and_other_planners_run(small_run):
    _, res = small_run
    assert res.guard_fired == 0
    sim = ContinuousExplorer(small_map(), SPACED)
    res2 = run_continuous_episode(sim, UtilityFrontierPlanner(), fallback=NearestFrontierPlanner(), max_time_s=60.0)
    assert res2.explored > 0.5
    check_motions(sim)


def test_mid_edge_turnaround_is_logged_and_safe():
    """A waypoint behind the robot mid-edge turns it around on the same edge."""
    sim = ContinuousExplorer(load_map("office:0"), LARGE)
    start = sim.current
    nbrs = [int(j) for j in sim.neighbour_nodes() if j != start]
    assert nbrs
    sim.set_route(sim.route_from_pose(nbrs[0]))
    driven, arrived = sim.drive(2.0)  # 2 of the 5 cells
    assert driven == pytest.approx(2.0) and not arrived and sim.current == start
    route = sim.route_from_pose(start)
    assert route == [start]  # turning back is the short way
    sim.set_route(route)
    assert sim.motion_log[-1][7] == 0  # logged as a reverse motion
    driven, arrived = sim.drive(10.0)
    assert arrived and driven == pytest.approx(2.0)
    assert sim.pose == (float(sim.graph.coords[start][0]), float(sim.graph.coords[start][1]))
    check_motions(sim)


class CheckingPlanner(UtilityFrontierPlanner):
    """Utility planner that, every few decisions, compares the sim's incrementally updated
    frontiers and graph (tight per-scan boxes, utilities deferred to the end of each drive)
    with ones rebuilt from scratch on the same belief."""

    def __init__(self, every: int = 2):
        super().__init__()
        self.every, self.calls, self.checked = every, 0, 0

    def plan(self, sim):
        from deepexplore.graph.informative import InformativeGraph
        from deepexplore.sensing.frontiers import FrontierMap

        self.calls += 1
        if self.calls % self.every == 0:
            frontiers = FrontierMap(sim.belief, sim.config.frontier_block)
            np.testing.assert_array_equal(sim.frontiers.frontier, frontiers.frontier)
            g = InformativeGraph(sim.map.shape, sim.map.start, sim.config)
            g.visited_keys[:] = sim.graph.visited_keys
            g.rebuild_all(sim.belief, frontiers)
            for key, (a, b) in ((k, (sim.graph.state_by_key()[k], g.state_by_key()[k]))
                                for k in ("nodes", "edges", "utility", "visible")):
                assert a == b, f"decision {self.calls}: {key} differ"
            self.checked += 1
        return super().plan(sim)


@pytest.mark.parametrize("defer", [True, False])
def test_incremental_sensing_equals_rebuild(defer, monkeypatch):
    monkeypatch.setattr(ContinuousExplorer, "defer_utility", defer)
    sim = ContinuousExplorer(small_map(), SPACED)
    planner = CheckingPlanner()
    res = run_continuous_episode(sim, planner, fallback=NearestFrontierPlanner(), max_time_s=60.0)
    assert planner.checked >= 5 and res.explored > 0.5
    check_motions(sim)


def test_deferred_utilities_change_nothing(monkeypatch):
    """Deferring utilities to the end of each drive is an optimisation only: same episode."""
    runs = []
    for defer in (True, False):
        monkeypatch.setattr(ContinuousExplorer, "defer_utility", defer)
        sim = ContinuousExplorer(load_map("office:0"), LARGE)
        # A decision cap, not a time cap: the makespan includes measured planning time.
        res = run_continuous_episode(sim, UtilityFrontierPlanner(), fallback=NearestFrontierPlanner(),
                                     max_time_s=1e6, max_decisions=40)
        runs.append((np.asarray(sim.trajectory), res.distance_m, res.explored, sim.graph.utility[: sim.graph.n].copy()))
    (ta, da, ea, ua), (tb, db, eb, ub) = runs
    np.testing.assert_array_equal(ta, tb)
    np.testing.assert_array_equal(ua, ub)
    assert da == db and ea == eb and da > 0


def test_play_episode_runs_the_motion_asked_for(small_run):
    """``make_explorer`` + ``play_episode`` (explore, benchmark, training's evaluation) play the
    same episodes as the two loops they dispatch to, and an unknown motion is refused by name."""
    from deepexplore.sim.explorer import Explorer

    def untimed(result) -> dict:  # the makespan includes the measured planning time
        return {k: v for k, v in result.record().items() if not k.endswith(("_ms", "_s")) and "ms_" not in k}

    _, direct = small_run
    sim = make_explorer(small_map(), SPACED.with_(motion="continuous"))
    ticks = []
    cont = play_episode(sim, NearestFrontierPlanner(), fallback=NearestFrontierPlanner(),
                        on_step=lambda s: ticks.append(s.clock))
    assert isinstance(sim, ContinuousExplorer) and cont.continuous
    assert untimed(cont) == untimed(direct) and cont.distance_m == direct.distance_m
    assert len(ticks) >= cont.decisions > 0 and ticks == sorted(ticks)  # one call per tick
    capped = play_episode(make_explorer(small_map(), SPACED, "continuous"), NearestFrontierPlanner(),
                          fallback=NearestFrontierPlanner(), max_steps=3)
    assert capped.end_reason == "max_time" and capped.makespan_s < cont.makespan_s
    disc = play_episode(make_explorer(small_map(), SPACED), NearestFrontierPlanner(),
                        fallback=NearestFrontierPlanner(), max_steps=7)
    ref = run_discrete_episode(Explorer(small_map(), SPACED), NearestFrontierPlanner(), max_steps=7)
    assert untimed(disc) == untimed(ref) and disc.steps == 7 and disc.end_reason == "max_steps"
    with pytest.raises(ValueError, match="motion must be one of discrete, continuous"):
        make_explorer(small_map(), SPACED, motion="teleport")


def test_bad_motion_is_refused_by_name_everywhere():
    """The benchmark (before any worker starts) and the settings refuse an unknown motion."""
    from deepexplore.bench import run_benchmark

    with pytest.raises(ValueError, match="motion must be one of discrete, continuous, not 'teleport'"):
        run_benchmark(["nearest"], ["generated:1"], motion="teleport", progress=False)
    with pytest.raises(ValueError, match="motion must be one of discrete, continuous, not 'warp'"):
        SMALL.with_(motion="warp")
