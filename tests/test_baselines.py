"""The paper's remaining baselines (issue 19): NBVP, TARE Local and DSVP in 2-D."""

from __future__ import annotations

import numpy as np
import pytest

from deepexplore.config import PROFILES, SMALL
from deepexplore.maps import generate_dungeon, load_map
from deepexplore.maps.gridmap import GridMap
from deepexplore.online import EngineConfig, ExplorationEngine
from deepexplore.planners import PLANNERS, NearestFrontierPlanner, Planner, make_planner
from deepexplore.planners.dsvp import DSVPlanner
from deepexplore.planners.hierarchical import _visibility
from deepexplore.planners.nbvp import NBVPlanner
from deepexplore.planners.rrt import visible_unknown
from deepexplore.planners.tare_local import TareLocalPlanner
from deepexplore.sensing.belief import FREE, OCCUPIED, UNKNOWN
from deepexplore.sensing.raycast import segment_clear
from deepexplore.sim import Explorer
from deepexplore.sim.continuous import ContinuousExplorer
from deepexplore.sim.episode import run_continuous_episode, run_discrete_episode
from test_continuous import check_motions
from test_online import FakeRobot, explore

NEW = ("nbvp", "tare-local", "dsvp")
LARGE = PROFILES["large"]
TINY_OFFICE = "office:1:width_m=40,height_m=30,corridors_x=1,corridors_y=1"


def explore_checked(sim: Explorer, planner, max_steps: int = 256, on_decision=None) -> list[tuple[int, int]]:
    """Run to completion, asserting every move is to a collision-free neighbour along a segment
    known free when it was taken (and free in the ground truth); return the trajectory."""
    truth = np.where(sim.map.free, FREE, OCCUPIED).astype(sim.belief.dtype)
    sim.reset()
    planner.reset(sim)
    while not sim.done and sim.steps < max_steps:
        target = planner.plan(sim)
        assert target is not None, f"{planner.name} gave up at step {sim.steps}, explored {sim.explored_ratio:.3f}"
        target = int(target)
        if on_decision is not None:
            on_decision(sim, planner, target)
        assert target != sim.current and target in set(sim.neighbour_nodes().tolist())
        (ax, ay), (bx, by) = sim.graph.coords[sim.current], sim.graph.coords[target]
        assert segment_clear(sim.belief, ax, ay, bx, by), "edge crosses unknown or occupied cells"
        assert sim.belief[by, bx] == FREE and segment_clear(truth, ax, ay, bx, by)
        sim.move_to(target)
    return list(sim.trajectory)


# --------------------------------------------------------------------------- registry and settings
def test_registered_and_built_from_specs():
    assert PLANNERS["nbvp"] is NBVPlanner and PLANNERS["tare-local"] is TareLocalPlanner
    assert PLANNERS["dsvp"] is DSVPlanner
    for name in NEW:
        p = make_planner(f"{name}:seed=3")
        assert isinstance(p, Planner) and p.name == name and p.seed == 3
    assert make_planner("nbvp:lam=0.25,initial_iterations=15").lam == 0.25


@pytest.mark.parametrize("spec, match", [
    ("nbvp:lam=-1", r"lam must be a finite number >= 0, got -1"),
    ("nbvp:extension=0", r"extension must be a finite number > 0"),
    ("nbvp:initial_iterations=300", r"initial_iterations \(300\) must be <= cutoff_iterations \(200\)"),
    ("nbvp:seed=-2", r"seed must be a whole number >= 0"),
    ("tare-local:sample_range=0", r"sample_range must be a whole number > 0"),
    ("tare-local:max_viewpoints=20", r"max_viewpoints must be between 1 and 15"),
    ("tare-local:horizon=-0.5", r"horizon must be a finite number > 0"),
    ("dsvp:frontier_bias=2", r"frontier_bias must be a probability in \[0, 1\], got 2"),
    ("dsvp:min_extension=1.0", r"min_extension \(1.0\) must be <= extension \(0.8\)"),
    ("dsvp:vertex_size=0", r"vertex_size must be a whole number > 0"),
    ("dsvp:vertex_size=300", r"vertex_size \(300\) must be <= cutoff_iterations \(200\)"),
])
def test_bad_settings_name_the_setting_and_its_range(spec, match):
    with pytest.raises(ValueError, match=match):
        make_planner(spec)


# --------------------------------------------------------------------------- completion, safety
@pytest.mark.parametrize("name", NEW)
@pytest.mark.parametrize("seed", [20, 21])
def test_completes_generated_maps_moving_only_through_known_free_cells(name, seed):
    sim = Explorer(generate_dungeon(seed), SMALL)
    planner = make_planner(name)
    explore_checked(sim, planner)
    assert sim.done, f"{name} on generated:{seed}: explored {sim.explored_ratio:.3f} in {sim.steps} steps"
    assert 10 < sim.steps < 256


@pytest.mark.parametrize("name", NEW)
def test_continuous_large_profile_completes_and_motions_are_known_free(name):
    sim = ContinuousExplorer(load_map(TINY_OFFICE), LARGE)
    res = run_continuous_episode(sim, make_planner(name), fallback=NearestFrontierPlanner())
    assert res.success and res.end_reason == "done", (res.end_reason, res.explored)
    assert check_motions(sim) > 10  # every edge known free when driven, and free in the truth


@pytest.mark.parametrize("name", NEW)
def test_runs_in_the_belief_only_engine(name):
    robot = FakeRobot("office:2:width_m=24,height_m=16,corridors_x=2,corridors_y=1", pad=(2, 6))
    engine = ExplorationEngine(EngineConfig(planner=name, robot_radius=0.2))
    plan, plans = explore(engine, robot)
    assert plan.status == "done" and robot.explored >= 0.98
    assert sum(p.source == "planner" for p in plans) >= 0.8 * (len(plans) - 1)


# --------------------------------------------------------------------------- seeds
def small_dungeon(seed: int):
    """A 320 x 240 Dungeon: a few rooms, explored in a couple of dozen decisions."""
    return generate_dungeon(seed, width=320, height=240, block=16, room_count=(3, 4))


@pytest.mark.parametrize("name", NEW)
def test_same_seed_same_run(name):
    m = small_dungeon(22)
    planner = make_planner(f"{name}:seed=5")
    a = run_discrete_episode(Explorer(m), planner).trajectory
    b = run_discrete_episode(Explorer(m), planner).trajectory  # reset() restores the generator
    c = run_discrete_episode(Explorer(m), make_planner(f"{name}:seed=5")).trajectory
    assert a == b == c


def test_the_seed_matters_for_the_sampling_planners():
    m = small_dungeon(22)
    for name in ("nbvp", "dsvp"):
        runs = {tuple(run_discrete_episode(Explorer(m), make_planner(f"{name}:seed={s}")).trajectory)
                for s in (1, 2, 3)}
        assert len(runs) > 1, f"{name}: three seeds gave one run"


# --------------------------------------------------------------------------- NBVP
def test_nbvp_gain_is_the_visible_unknown_count_by_hand():
    """A 41 x 41 belief, vertex at (10, 10), gain range 10, the lidar's 720 rays:

    - unknown block A, x 11..14, y 5..8: 16 cells within 6.4 of the vertex, in plain sight
      (the rays to its far cells run through its near ones: unknown cells do not block);
    - unknown block B, x 3..6, y 5..8: 16 more cells within 8.6, in sight;
    - one unknown cell at (10, 21) and a block at x 25..27, y 9..11: beyond the range;
    - an occupied wall along y = 14 with unknown cells behind it (rows 15..20): hidden.
    So 32. An occupied column x = 8, y 0..13 then hides B (every ray to it crosses that
    column between y 5 and 10): 16. Without the y = 14 wall the cells of rows 15..19 within
    9.5 of the vertex come into view (a ray's end cell, e.g. the rim cell (10, 20), is not
    reached, as in the lidar)."""
    b = np.full((41, 41), FREE, dtype=np.uint8)
    b[5:9, 11:15] = UNKNOWN
    b[5:9, 3:7] = UNKNOWN
    b[21, 10] = UNKNOWN
    b[14, :] = OCCUPIED
    b[15:21, :] = UNKNOWN
    b[9:12, 25:28] = UNKNOWN
    assert visible_unknown(b, 10.0, 10.0, 10.0) == 32
    shadow = b.copy()
    shadow[0:14, 8] = OCCUPIED
    assert visible_unknown(shadow, 10.0, 10.0, 10.0) == 16
    open_ = b.copy()
    open_[14, :] = FREE
    yy, xx = np.mgrid[0:41, 0:41]
    inner = ((yy >= 15) & ((xx - 10) ** 2 + (yy - 10) ** 2 <= 9.5 ** 2)).sum()
    disc = ((yy >= 15) & ((xx - 10) ** 2 + (yy - 10) ** 2 <= 10 ** 2)).sum()
    assert inner <= visible_unknown(open_, 10.0, 10.0, 10.0) - 32 <= disc


def test_nbvp_tree_values_are_discounted_branch_sums_and_the_first_edge_is_taken():
    sim = Explorer(generate_dungeon(23), SMALL)
    p = NBVPlanner(seed=1)
    p.reset(sim)
    nxt = p.plan(sim)
    t = p.last_tree
    u = p.cells_per_metre(sim)
    assert t.n - 1 >= p.initial_iterations and t.best > 0
    for v in range(1, t.n):
        g = visible_unknown(sim.belief, t.xy[v, 0], t.xy[v, 1], p.gain_range * u)
        assert t.gain[v] == g
        want = t.value[t.parent[v]] + g * np.exp(-p.lam / u * t.dist[v])
        assert t.value[v] == pytest.approx(want)
        seg = np.hypot(*(t.xy[v] - t.xy[t.parent[v]]))
        assert seg <= p.extension * u + 1e-9
        assert t.dist[v] == pytest.approx(t.dist[t.parent[v]] + seg)
    assert t.best == int(np.argmax(t.value))
    # The robot heads for the first vertex of the best branch: the move brings it closer.
    first = t.xy[t.branch(t.best)[0]]
    here, there = sim.graph.coords[sim.current], sim.graph.coords[nxt]
    assert np.hypot(*(there - first)) < np.hypot(*(here - first))
    # The rest of the branch is remembered for the next tree.
    assert np.allclose(p._branch, t.xy[t.branch(t.best)[1:]])


def test_nbvp_decision_is_fast_on_the_small_profile():
    r = run_discrete_episode(Explorer(generate_dungeon(24)), NBVPlanner())
    assert r.success and 1e3 * r.planning_s_median < 100, r.planning_s_median


# --------------------------------------------------------------------------- TARE Local
def test_tare_local_replans_every_step_and_covers_the_local_frontier():
    sim = Explorer(generate_dungeon(25), SMALL)
    p = TareLocalPlanner()
    checked = []

    def on_decision(sim, planner, target):
        tour = planner.last_plan["local_tour"]
        if len(tour) < 2:
            return
        g, cfg = sim.graph, sim.config
        half = planner.horizon * cfg.sensor_range
        dist, _ = g.shortest_paths(sim.current)
        cand = sim.frontier_candidates(np.isfinite(dist))
        near = cand[np.abs(g.coords[cand] - g.coords[sim.current]).max(axis=1) <= half]
        pts = sim.frontiers.points()
        pts = pts[np.abs(pts - g.coords[sim.current]).max(axis=1) <= half + cfg.utility_range]
        vis = _visibility(sim.belief, g.coords[near].astype(np.int64), pts, float(cfg.utility_range))
        covered = _visibility(sim.belief, g.coords[tour].astype(np.int64), pts, float(cfg.utility_range)).any(0)
        # Coverage constraint: no local viewpoint would add more than the threshold.
        assert (vis & ~covered).sum(axis=1).max() <= cfg.utility_threshold
        assert set(tour) <= set(near.tolist())
        checked.append(sim.steps)

    explore_checked(sim, p, on_decision=on_decision)
    assert sim.done and len(checked) > 5
    # Replanned at every decision but those the loop guard holds.
    assert p.stats["replans"] >= 0.9 * p.stats["decisions"] and p.stats["guard"] <= 2


def test_tare_local_with_no_finite_tour_goes_to_the_nearest_candidate(monkeypatch):
    """On a directed graph (anchor nodes) the chosen viewpoints can be out of each other's
    reach, every tour infinite: the planner then heads for the nearest candidate, as in the
    end game, rather than failing."""
    import deepexplore.planners.tare_local as tare_local
    monkeypatch.setattr(tare_local, "path_length", lambda cost, start, order: float("inf"))
    sim = Explorer(generate_dungeon(25), SMALL)
    p = TareLocalPlanner()
    p.reset(sim)
    target = p.plan(sim)
    assert target is not None and sim.graph.is_neighbour(sim.current, int(target))


def test_tare_local_loop_guard_ends_a_shuttle():
    """Dungeon test map img_4972 (a file of the shared set, skipped without it): without the
    guard the exit flipped sides at every step and the robot shuttled between two nodes until
    the decision limit; with it the map is explored."""
    import os
    from pathlib import Path
    path = Path(os.environ.get("DEEPEXPLORE_SHARED", Path(__file__).resolve().parents[2] / "shared"))
    path = path / "maps" / "dungeon-train" / "img_4972.png"
    if not path.is_file():
        pytest.skip(f"{path} not available")
    p = TareLocalPlanner()
    r = run_discrete_episode(Explorer(load_map(path)), p)
    assert r.success and p.stats["guard"] >= 1


# --------------------------------------------------------------------------- DSVP
def corridor() -> GridMap:
    """A 620 px corridor, the robot in its middle: both ends are unknown at the start."""
    free = np.zeros((480, 640), dtype=bool)
    free[226:253, 10:631] = True
    return GridMap(free=free, start=(320, 240), name="corridor")


def test_dsvp_relocates_when_its_local_region_is_exhausted():
    """DSVP explores one end of the corridor with its local tree; at that end, nothing within its
    local box is unknown, so its tree finds no gain, and it relocates to the global vertex (its
    start) that sees the other end's frontier, more than a local box away."""
    sim = Explorer(corridor(), SMALL)
    p = DSVPlanner()
    events = []

    def on_decision(sim, planner, target):
        if planner.stats["relocations"] > len(events):
            events.append((sim.position, dict(planner.last_plan), planner.last_tree))

    explore_checked(sim, p, on_decision=on_decision)
    assert sim.done
    assert p.stats["explore"] > 0 and len(events) == p.stats["relocations"] >= 1
    (x, _), plan, tree = events[0]
    u = p.cells_per_metre(sim)
    assert plan["stage"] == "relocate" and plan["best_gain"] == 0
    assert tree is None or tree.best < 0 or tree.gain.max() == 0  # the local RRT found no gain
    assert abs(plan["frontier"][0] - x) > p.local_bound * u  # the frontier is outside the local box
    assert plan["goal"] in p._global  # a vertex of the global graph


def test_dsvp_local_tree_stays_in_its_box_and_grows_towards_gain():
    sim = Explorer(generate_dungeon(26), SMALL)
    p = DSVPlanner()
    p.reset(sim)
    p.plan(sim)
    t = p.last_tree
    b = p.local_bound * p.cells_per_metre(sim)
    here = np.asarray(sim.position, dtype=float)
    assert 0 < t.added <= p.cutoff_iterations
    assert (np.abs(t.xy - here) <= b + 1e-9).all()
    ext, min_ext = p._extension(sim)
    assert ext >= 22 - 1e-9 and min_ext == pytest.approx(0.75 * ext)  # raised to a lattice spacing
    d = np.hypot(*(t.xy[:, None, :] - t.xy[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    assert d.min() >= min_ext - 1e-9  # DSVP's minimum vertex spacing
    for v in range(1, t.n):  # each vertex's own gain, discounted by its tree distance
        assert t.value[v] == pytest.approx(t.gain[v] * np.exp(-p.lam / p.cells_per_metre(sim) * t.dist[v]))
    assert t.best >= 0 and t.value[t.best] == pytest.approx(t.value.max())
