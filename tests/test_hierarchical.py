"""Tests for the TARE-like hierarchical planner (local viewpoint tour + global cluster TSP)."""

from __future__ import annotations

import numpy as np
import pytest

from deepexplore.maps import generate_dungeon
from deepexplore.planners import PLANNERS, NearestFrontierPlanner, UtilityFrontierPlanner, make_planner
from deepexplore.planners.hierarchical import HierarchicalPlanner
from deepexplore.planners.tsp import open_tour
from deepexplore.sim import Explorer
from deepexplore.sim.episode import run_discrete_episode


def explore_checked(sim: Explorer, planner, max_steps: int = 256) -> list[int]:
    """Run to completion, asserting every move is a collision-free neighbour; return node keys."""
    sim.reset()
    planner.reset(sim)
    keys = []
    while not sim.done and sim.steps < max_steps:
        target = planner.plan(sim)
        assert target is not None, "gave up before the map was explored"
        assert target != sim.current
        assert target in set(sim.neighbour_nodes().tolist())
        keys.append(int(sim.graph.keys[target]))
        sim.move_to(int(target))
    return keys


def test_registered():
    assert PLANNERS["hierarchical"] is HierarchicalPlanner
    assert make_planner("hierarchical").name == "hierarchical"


def test_open_tour_exact_and_heuristic_agree_on_a_line():
    # Points on a line, robot at 0: the shortest open path visits them in order.
    x = np.array([0.0, 5.0, 1.0, 3.0, 2.0, 4.0])
    cost = np.abs(x[:, None] - x[None, :])
    exact = open_tour(cost, exact_max=16)
    heur = open_tour(cost, exact_max=0)
    assert [x[i] for i in exact] == [1.0, 2.0, 3.0, 4.0, 5.0]
    assert [x[i] for i in heur] == [1.0, 2.0, 3.0, 4.0, 5.0]
    # A fixed end goes last, even when it is near the start.
    fixed = open_tour(np.abs(np.array([0.0, 5.0, 3.0, 1.0])[:, None] - np.array([0.0, 5.0, 3.0, 1.0])[None, :]),
                      exact_max=16, end_fixed=True)
    assert fixed[-1] == 3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_completes_small_maps_with_valid_moves(seed):
    sim = Explorer(generate_dungeon(seed))
    planner = HierarchicalPlanner()
    explore_checked(sim, planner)
    assert sim.done, f"explored only {sim.explored_ratio:.3f}"
    assert planner.stats["replans"] > 0


def test_deterministic():
    m = generate_dungeon(3)
    a = explore_checked(Explorer(m), HierarchicalPlanner())
    b = explore_checked(Explorer(m), HierarchicalPlanner())
    assert a == b


@pytest.mark.slow  # ~7-8 s end to end (.ci/run runs -m slow)
def test_path_length_vs_nearest_and_utility(capsys):
    dist = {"nearest": [], "utility": [], "hierarchical": []}
    ms = []
    for seed in range(10):
        m = generate_dungeon(seed)
        for name, planner in (("nearest", NearestFrontierPlanner()), ("utility", UtilityFrontierPlanner()),
                              ("hierarchical", HierarchicalPlanner())):
            r = run_discrete_episode(Explorer(m), planner)
            assert r.success or name != "hierarchical", f"hierarchical failed on generated:{seed}"
            dist[name].append(r.distance_cells)
            if name == "hierarchical":
                ms += [1e3 * t for t in r.planning_s]
    mean = {k: float(np.mean(v)) for k, v in dist.items()}
    with capsys.disabled():
        print("\nmean path on generated:0-9 (px): "
              + ", ".join(f"{k} {v:.1f}" for k, v in mean.items())
              + f"; hierarchical planning median {np.median(ms):.2f} ms")
    assert mean["hierarchical"] <= 1.03 * mean["nearest"]
