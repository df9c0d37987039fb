"""Tests for the full-knowledge oracle planner, its cover/TSP pieces and its lower bound."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from deepexplore.config import SMALL
from deepexplore.maps import GridMap, generate_dungeon
from deepexplore.planners import PLANNERS, Planner, make_planner
from deepexplore.planners.cover_tour import plan_cover_tour
from deepexplore.planners.coverage_model import CoverageModel, pack_bits, popcount
from deepexplore.planners.oracle import OraclePlanner
from deepexplore.planners.tour_bound import tour_lower_bound
from deepexplore.planners.tsp import held_karp_open, ortools_open_path, path_length, solve_open_tsp
from deepexplore.sensing.belief import FREE, new_belief
from deepexplore.sensing.lidar import scan
from deepexplore.sim import Explorer
from deepexplore.sim.episode import run_discrete_episode

SEEDS = [30, 31, 32, 33]
FAST = {"lns_iters": 20}  # keeps the tests quick; the default (100) is for benchmarks


def explore_checked(sim: Explorer, planner: Planner, max_steps: int = 256, meddle=None) -> None:
    """Run to completion, asserting every chosen waypoint is a collision-free neighbour.

    ``meddle(sim, choice) -> node`` may replace the planner's choice (as DAgger's learner does).
    """
    sim.reset()
    planner.reset(sim)
    while not sim.done and sim.steps < max_steps:
        target = planner.plan(sim)
        assert target is not None, "oracle gave up before the map was explored"
        assert target in sim.neighbour_nodes(), f"{target} is not a neighbour of {sim.current}"
        if meddle is not None:
            target = meddle(sim, target)
        sim.move_to(int(target))


@pytest.fixture(scope="module")
def episodes():
    out = {}
    for seed in SEEDS:
        m = generate_dungeon(seed)
        planner = OraclePlanner(**FAST)
        oracle = run_discrete_episode(Explorer(m, SMALL), planner)
        nearest = run_discrete_episode(Explorer(m, SMALL), make_planner("nearest"))
        out[seed] = (oracle, nearest, planner.stats)
    return out


# --------------------------------------------------------------------------- episodes
def test_registered():
    assert PLANNERS["oracle"] is OraclePlanner
    p = make_planner("oracle", lns_iters=5)
    assert isinstance(p, Planner) and p.name == "oracle" and p.lns_iters == 5


@pytest.mark.parametrize("seed", SEEDS)
def test_oracle_completes_generated_map(episodes, seed):
    oracle, _, stats = episodes[seed]
    assert oracle.success and oracle.end_reason == "done", (seed, oracle.explored, oracle.end_reason)
    assert oracle.steps < 256
    # The executed tour is the planned one up to small deviations of the informative graph.
    assert oracle.distance_cells <= stats["planned_length"] * 1.1 + 1e-6
    assert stats["frontier_steps"] == 0


def test_every_move_is_a_valid_neighbour():
    sim = Explorer(generate_dungeon(SEEDS[0]), SMALL)
    explore_checked(sim, OraclePlanner(**FAST))
    assert sim.done


def test_oracle_shorter_than_nearest(episodes):
    o = np.mean([episodes[s][0].distance_cells for s in SEEDS])
    n = np.mean([episodes[s][1].distance_cells for s in SEEDS])
    assert o < 0.9 * n, (o, n)
    assert all(episodes[s][0].distance_cells < episodes[s][1].distance_cells for s in SEEDS)


def test_deterministic(episodes):
    seed = SEEDS[1]
    again = run_discrete_episode(Explorer(generate_dungeon(seed), SMALL), OraclePlanner(**FAST))
    first = episodes[seed][0]
    assert again.distance_cells == first.distance_cells
    assert again.trajectory == first.trajectory


def test_completes_when_someone_else_drives():
    """DAgger: a learner overrides the oracle's choice at random; the oracle must cope."""
    rng = np.random.default_rng(0)
    sim = Explorer(generate_dungeon(SEEDS[2]), SMALL)
    planner = OraclePlanner(**FAST)

    def meddle(sim, choice):
        if rng.random() < 0.3:
            nbrs = sim.neighbour_nodes()
            return int(rng.choice(nbrs[nbrs != sim.current]))
        return choice

    explore_checked(sim, planner, meddle=meddle)
    assert sim.done
    assert planner.stats["displaced"] > 0


def test_hand_made_rooms():
    """Two rooms and a corridor on a small hand-made map (no generator involved)."""
    free = np.zeros((120, 200), dtype=bool)
    free[10:110, 10:80] = True     # west room
    free[10:110, 120:190] = True   # east room
    free[55:70, 80:120] = True     # corridor
    free[30:40, 40:50] = False     # a pillar
    m = GridMap(free, (20, 20), name="rooms")
    oracle = run_discrete_episode(Explorer(m, SMALL), OraclePlanner(**FAST))
    nearest = run_discrete_episode(Explorer(m, SMALL), make_planner("nearest"))
    assert oracle.success and nearest.success
    assert oracle.distance_cells <= nearest.distance_cells + 1e-6


def test_start_sees_everything():
    free = np.zeros((60, 60), dtype=bool)
    free[20:40, 20:40] = True
    sim = Explorer(GridMap(free, (30, 30)), SMALL)
    planner = OraclePlanner(**FAST)
    res = run_discrete_episode(sim, planner)
    assert res.success and res.steps == 0 and planner.tour == []


# --------------------------------------------------------------------------- pieces
def test_visibility_matches_the_lidar():
    sim = Explorer(generate_dungeon(SEEDS[0]), SMALL)
    model = CoverageModel(sim)
    cfg = sim.config
    for i in np.linspace(0, model.gt.n - 1, 7).astype(int):
        b = new_belief(sim.map.shape)
        p = tuple(int(v) for v in model.gt.coords[i])
        count = scan(b, sim.map.free, sim.reachable, p, cfg.sensor_range, cfg.num_rays, cfg.max_wall_cells)
        expect = pack_bits((b == FREE).ravel()[model.reach_flat])
        assert np.array_equal(model.vis[i], expect)
        assert popcount(model.vis[i]) == count


def test_planned_route_covers_and_replays():
    """The plan leaves <= done_unknown_cells unseen, and scanning along it really does."""
    sim = Explorer(generate_dungeon(SEEDS[3]), SMALL)
    model = CoverageModel(sim)
    start = model.gt_index(int(sim.graph.keys[sim.current]))
    plan = plan_cover_tour(model, start, model.seen_bits(sim.belief), lns_iters=10)
    assert plan["unseen"] <= SMALL.done_unknown_cells
    b = sim.belief.copy()
    route = [start] + plan["order"]
    nodes = [start] + [v for a, c in zip(route[:-1], route[1:], strict=True) for v in model.path_nodes(a, c)[1:]]
    cfg = sim.config
    for v in nodes:
        scan(b, sim.map.free, sim.reachable, tuple(int(x) for x in model.gt.coords[v]),
             cfg.sensor_range, cfg.num_rays, cfg.max_wall_cells)
    unseen = int((sim.reachable & (b != FREE)).sum())
    assert unseen == plan["unseen"]
    assert abs(path_length(model.D, start, plan["order"]) - plan["length"]) < 1e-9


def test_open_tsp_exact_and_ortools():
    rng = np.random.default_rng(1)
    pts = rng.random((8, 2)) * 100
    cost = np.hypot(*(pts[:, None] - pts[None]).transpose(2, 0, 1))
    cost[2, 5] += 30.0  # asymmetric
    brute = min(itertools.permutations(range(1, 8)),
                key=lambda o: cost[0, o[0]] + sum(cost[a, b] for a, b in zip(o[:-1], o[1:], strict=True)))

    def length(o):
        return cost[0, o[0]] + sum(cost[a, b] for a, b in zip(o[:-1], o[1:], strict=True))

    assert abs(length(list(held_karp_open(cost))) - length(brute)) < 1e-9
    assert length(list(ortools_open_path(cost, 0.3))) <= length(brute) * 1.02
    # solve_open_tsp maps back to node ids and skips the start.
    D = cost.copy()
    order = solve_open_tsp(D, 0, [3, 1, 0, 2])
    assert sorted(order) == [1, 2, 3]


def test_lower_bound_below_tour(episodes):
    seed = SEEDS[0]
    sim = Explorer(generate_dungeon(seed), SMALL)
    model = CoverageModel(sim)
    start = model.gt_index(int(sim.graph.keys[sim.current]))
    lb = tour_lower_bound(sim, model, start)
    assert 0 < lb["lower_bound"] <= episodes[seed][0].distance_cells + 1e-6
    assert lb["lower_bound"] <= episodes[seed][1].distance_cells
