"""Tests for the classical planners and the episode loop."""

from __future__ import annotations

import csv
import dataclasses
import heapq
import os
from pathlib import Path

import numpy as np
import pytest

from deepexplore.config import SMALL
from deepexplore.maps import generate_dungeon, load_map
from deepexplore.planners import (
    PLANNERS,
    NearestFrontierPlanner,
    Planner,
    UtilityFrontierPlanner,
    make_planner,
    parse_planner_spec,
)
from deepexplore.sim import Explorer
from deepexplore.sim.episode import EpisodeResult, run_discrete_episode

SHARED = Path(os.environ.get("DEEPEXPLORE_SHARED", Path(__file__).resolve().parents[2] / "shared"))
DUNGEON = SHARED / "maps" / "dungeon-train"
REFERENCE = SHARED / "reference" / "nearest-frontier-train100.csv"


# --------------------------------------------------------------------------- helpers
def my_dijkstra(sim: Explorer, source: int) -> np.ndarray:
    """Graph distances from ``source`` over the collision-free k-NN slots (directed), by heapq."""
    g = sim.graph
    adj: list[list[tuple[int, float]]] = [[] for _ in range(g.n)]
    for i in range(g.n):
        for s in range(g.knn_count[i]):
            j = int(g.knn[i, s])
            if g.edge_ok[i, s] and j != i:
                adj[i].append((j, float(np.hypot(*(g.coords[j] - g.coords[i])))))
    dist = np.full(g.n, np.inf)
    dist[source] = 0.0
    heap = [(0.0, source)]
    while heap:
        d, i = heapq.heappop(heap)
        if d > dist[i]:
            continue
        for j, w in adj[i]:
            if d + w < dist[j] - 1e-12:
                dist[j] = d + w
                heapq.heappush(heap, (d + w, j))
    return dist


def explore_checked(sim: Explorer, planner: Planner, max_steps: int = 256, on_decision=None) -> int:
    """Run to completion, asserting every move is a valid neighbour; return steps."""
    sim.reset()
    planner.reset(sim)
    while not sim.done and sim.steps < max_steps:
        target = planner.plan(sim)
        assert target is not None, f"{planner.name} gave up at step {sim.steps}, explored {sim.explored_ratio:.3f}"
        target = int(target)
        if on_decision is not None:
            on_decision(sim, target)
        valid = sim.neighbour_nodes()
        assert target in valid and target != sim.current, f"invalid move {sim.current} -> {target}"
        sim.move_to(target)
    return sim.steps


# --------------------------------------------------------------------------- completion
@pytest.mark.parametrize("name", ["nearest", "utility"])
@pytest.mark.parametrize("seed", [20, 21, 22])
def test_planner_completes_generated_map(name, seed):
    sim = Explorer(generate_dungeon(seed), SMALL)
    planner = make_planner(name)
    assert isinstance(planner, Planner)
    steps = explore_checked(sim, planner)
    assert sim.done, f"{name} on generated:{seed}: explored {sim.explored_ratio:.3f} in {steps} steps"
    assert sim.unknown_reachable <= SMALL.done_unknown_cells
    assert 10 < steps < 256
    assert sim.travel_distance > 0


def first_step_of_shortest_path(sim: Explorer, nxt: int) -> bool | None:
    """Is ``nxt`` the first node of a shortest path to a nearest utility > 0 node (None: no such node)?"""
    g = sim.graph
    cur = sim.current
    dist = my_dijkstra(sim, cur)
    cand = [i for i in range(g.n) if g.utility[i] > 0 and i != cur and np.isfinite(dist[i])]
    if not cand:
        return None
    dmin = min(dist[i] for i in cand)
    nearest = [i for i in cand if dist[i] <= dmin + 1e-6]
    step = float(np.hypot(*(g.coords[nxt] - g.coords[cur])))
    from_next = my_dijkstra(sim, nxt)
    return any(abs(step + from_next[t] - dmin) < 1e-6 for t in nearest)


def test_nearest_decision_is_first_step_of_shortest_path():
    sim = Explorer(generate_dungeon(23), SMALL)
    checked = []

    def on_decision(sim, nxt):
        ok = first_step_of_shortest_path(sim, nxt)
        if ok is None:
            return  # only the end-game fallback (visible frontiers below the threshold) is left
        assert ok, f"step {sim.steps}: move {sim.current}->{nxt} is not on a shortest path to a nearest node"
        checked.append(sim.steps)

    explore_checked(sim, NearestFrontierPlanner(), on_decision=on_decision)
    assert sim.done
    assert len(checked) > 20


def test_nearest_check_has_teeth():
    """Other valid moves fail the shortest-path check that the planner's move passes."""
    sim = Explorer(generate_dungeon(23), SMALL)
    nxt = NearestFrontierPlanner().plan(sim)
    assert first_step_of_shortest_path(sim, nxt)
    others = [int(j) for j in sim.neighbour_nodes() if j not in (nxt, sim.current)]
    assert others and not all(first_step_of_shortest_path(sim, j) for j in others)


def test_utility_goal_trades_gain_against_distance():
    """Tiny potential scale: the goal is the highest-gain node; zero gain scale: the nearest."""
    differs = 0
    for seed in range(24, 30):
        sim = Explorer(generate_dungeon(seed), SMALL)
        g = sim.graph
        dist = my_dijkstra(sim, sim.current)
        cand = [i for i in range(g.n) if g.utility[i] > 0 and i != sim.current and np.isfinite(dist[i])]
        greedy = UtilityFrontierPlanner(potential_scale=1e-6, gain_scale=1.0)
        greedy.reset(sim)
        nxt = greedy.plan(sim)
        assert nxt in sim.neighbour_nodes()
        goal = int(g.index_of_key[greedy.goal_key])
        assert g.utility[goal] == max(g.utility[cand])
        lazy = UtilityFrontierPlanner(potential_scale=1.0, gain_scale=0.0)
        lazy.reset(sim)
        lazy.plan(sim)
        goal2 = int(g.index_of_key[lazy.goal_key])
        assert dist[goal2] == pytest.approx(min(dist[cand]))
        differs += goal != goal2
    assert differs > 0


# --------------------------------------------------------------------------- run_episode
def test_run_episode_records():
    sim = Explorer(generate_dungeon(25), SMALL)
    result = run_discrete_episode(sim, make_planner("nearest"))
    assert isinstance(result, EpisodeResult)
    assert result.success and result.end_reason == "done"
    assert result.steps == sim.steps == len(result.trajectory) - 1
    assert result.trajectory[0] == sim.map.start and result.trajectory[-1] == sim.position
    segs = np.diff(np.array(result.trajectory, dtype=float), axis=0)
    assert result.distance_cells == pytest.approx(np.hypot(segs[:, 0], segs[:, 1]).sum())
    assert result.explored == sim.explored_ratio
    assert len(result.planning_s) == result.steps
    assert all(t >= 0 for t in result.planning_s)
    assert result.planning_s_median == pytest.approx(float(np.median(result.planning_s)))
    assert result.planning_s_p95 >= result.planning_s_median
    rec = result.record()
    assert list(rec) == ["map", "planner", "distance", "steps", "explored", "success", "planning_ms_median",
                         "planning_ms_p95", "setup_ms", "end_reason", "rescues", "decisions",
                         "fallback_decisions", "gap_anchors", "loop", "coverage"]
    assert rec["planner"] == "nearest" and rec["map"] == sim.map.name
    assert rec["steps"] == result.steps and rec["success"] is True and rec["rescues"] == 0
    assert rec["distance"] == pytest.approx(result.distance_cells, abs=0.01)
    # run_episode resets the sim: a second run is the same episode.
    again = run_discrete_episode(sim, make_planner("nearest"))
    assert again.trajectory == result.trajectory and again.distance_cells == result.distance_cells


def test_run_episode_max_steps_and_no_target():
    sim = Explorer(generate_dungeon(25), SMALL)
    result = run_discrete_episode(sim, make_planner("utility"), max_steps=5)
    assert result.steps == 5 and not result.success and result.end_reason == "max_steps"

    class GiveUp:
        name = "give-up"

        def reset(self, sim):
            pass

        def plan(self, sim):
            return None

    # A planner that finds nothing while frontiers are reachable: the loop drives on towards
    # the nearest one (graph/anchors.py) and counts each such decision.
    result = run_discrete_episode(sim, GiveUp(), max_steps=4)
    assert result.steps == 4 and result.end_reason == "max_steps" and result.rescues == 4
    assert result.distance_cells > 0 and len(result.planning_s) == 4
    # Nothing left anywhere but the done criterion unmet (it never is here): no_target.
    never_done = Explorer(generate_dungeon(25), dataclasses.replace(SMALL, done_unknown_cells=-1))
    result = run_discrete_episode(never_done, GiveUp())
    assert result.end_reason == "no_target" and not result.success and result.explored > 0.99
    assert result.rescues == result.steps > 0


def test_run_episode_on_step_callback():
    sim = Explorer(generate_dungeon(26), SMALL)
    seen = []
    result = run_discrete_episode(sim, make_planner("nearest"), max_steps=7, on_step=lambda s: seen.append(s.steps))
    assert seen == list(range(1, result.steps + 1))


def test_make_planner_unknown_name():
    with pytest.raises(ValueError) as exc:
        make_planner("nearset")
    msg = str(exc.value)
    assert "nearset" in msg
    for name in PLANNERS:
        assert name in msg
    assert "nearest" in msg and "utility" in msg


def test_make_planner_kwargs():
    p = make_planner("utility", potential_scale=2.0, patience=3)
    assert isinstance(p, UtilityFrontierPlanner) and p.potential_scale == 2.0 and p.patience == 3
    with pytest.raises(ValueError, match="no setting bogus"):
        make_planner("nearest", bogus=1)


def test_planner_spec_sets_constructor_arguments():
    p = make_planner("utility:potential_scale=1.5:patience=2")
    assert isinstance(p, UtilityFrontierPlanner) and p.potential_scale == 1.5 and p.patience == 2
    assert parse_planner_spec("drl-dense") == ("drl-dense", {})
    assert parse_planner_spec("utility:gain_scale=2") == ("utility", {"gain_scale": 2})
    # keyword arguments override the spec's settings
    assert make_planner("utility:patience=2", patience=7).patience == 7


@pytest.mark.parametrize("spec, match", [
    ("utility:potential_scale", "write NAME:KEY=VALUE"),
    ("utility:=3", "write NAME:KEY=VALUE"),
    ("utility:speed=3", "no setting speed.*potential_scale, gain_scale, patience"),
    ("nearset:patience=3", "unknown planner 'nearset'"),
])
def test_planner_spec_errors_name_the_problem(spec, match):
    with pytest.raises(ValueError, match=match):
        make_planner(spec)


# --------------------------------------------------------------------------- fidelity
def test_nearest_fidelity_on_training_maps():
    if not (DUNGEON / "1.png").is_file() or not REFERENCE.is_file():
        pytest.skip(f"Dungeon maps or reference not available under {SHARED}")
    ref = {r["map"]: r for r in csv.DictReader(REFERENCE.open())}
    ours, theirs = [], []
    for i in range(1, 6):
        name = f"{i}.png"
        sim = Explorer(load_map(DUNGEON / name), SMALL)
        result = run_discrete_episode(sim, make_planner("nearest"))
        want = float(ref[name]["distance_px"])
        assert result.success, f"{name}: not completed ({result.end_reason}, {result.explored:.3f})"
        assert abs(result.distance_cells - want) <= 0.25 * want, \
            f"{name}: {result.distance_cells:.1f} vs reference {want:.1f}"
        ours.append(result.distance_cells)
        theirs.append(want)
    assert abs(np.mean(ours) / np.mean(theirs) - 1) < 0.10


def test_the_simulator_and_the_robot_engine_both_give_planners_their_view():
    """PlannerView is what a belief-only planner reads: the simulator's Explorer and the robot
    engine's belief state both provide every member of it."""
    from deepexplore.config import PROFILES
    from deepexplore.maps import load_map
    from deepexplore.online.closedloop import run_episode
    from deepexplore.planners.base import PlannerView

    class Recording(NearestFrontierPlanner):
        seen: list = []

        def plan(self, sim):
            self.seen.append((type(sim).__name__, isinstance(sim, PlannerView)))
            return super().plan(sim)

    run_episode(generate_dungeon(4), Recording(), PROFILES["small"], max_steps=3)
    office = load_map("office:2:width_m=24,height_m=16,corridors_x=2,corridors_y=1")
    run_episode(office, Recording(), PROFILES["large"], "engine", max_steps=3)
    assert {name for name, _ in Recording.seen} == {"Explorer", "BeliefState"}
    assert all(ok for _, ok in Recording.seen)


def test_belief_only_planners_are_typed_on_the_view_not_the_simulator():
    """Only the privileged planners (and the rollout teacher's look-ahead) may name the
    simulator's Explorer; every other planner module reads the PlannerView."""
    import ast
    from pathlib import Path

    import deepexplore.planners as pkg

    # base.py names both: its Planner protocol is typed on either view (for type checkers only).
    privileged = {"oracle.py", "rollout.py", "coverage_model.py", "tour_bound.py", "base.py"}
    for path in sorted(Path(pkg.__file__).parent.glob("*.py")):
        if path.name in privileged:
            continue
        tree = ast.parse(path.read_text())
        names = {alias.name for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)
                 and node.module == "deepexplore.sim.explorer" for alias in node.names}
        assert "Explorer" not in names, path.name
