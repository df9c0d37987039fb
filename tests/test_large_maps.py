"""Large-scale settings and maps: the ``large`` profile and the office / forest generators."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy import ndimage
from scipy.sparse.csgraph import breadth_first_order

from deepexplore.config import LARGE, PROFILES, SMALL, SimConfig, profile_names
from deepexplore.maps import GENERATORS, MapError, list_map_specs, load_map
from deepexplore.maps.forest import generate_forest
from deepexplore.maps.office import _lattice_pairs, generate_office

EIGHT = np.ones((3, 3), dtype=bool)


@pytest.fixture(scope="module")
def offices():
    return [load_map(f"office:{s}") for s in range(4)]


@pytest.fixture(scope="module")
def forests():
    return [load_map(f"forest:{s}") for s in range(3)]


# ------------------------------------------------------------------------------------------
# profiles


def test_small_profile_unchanged():
    assert PROFILES["small"] == SimConfig() and PROFILES["small"] is SMALL
    s = SMALL
    assert (s.sensor_range, s.frontier_block, s.node_grid) == (80.0, 4, (30, 30))
    assert (s.node_spacing, s.k_neighbors) == (None, 20)
    assert (s.utility_margin, s.utility_threshold, s.coord_scale, s.utility_scale) == (10.0, 5, 640.0, 50.0)
    assert (s.done_unknown_cells, s.done_explored_ratio, s.max_steps) == (250, None, 256)
    assert s.name == "small" and s.resolution == 1.0


def test_large_profile_values():
    c = PROFILES["large"]
    assert c is LARGE and c.name == "large" and profile_names() == ["large", "small"]
    assert SimConfig.from_profile("large") == c
    assert SimConfig.from_profile("large", k_sparse=12).k_sparse == 12
    with pytest.raises(ValueError, match="small"):
        SimConfig.from_profile("huge")
    # the paper's §V-B settings, in metres
    assert c.resolution == 0.4
    assert c.metres(c.sensor_range) == pytest.approx(20.0)
    assert c.metres(c.node_spacing) == pytest.approx(2.0)
    assert c.metres(c.sparse_radius) == pytest.approx(12.0)
    assert (c.k_neighbors, c.k_sparse) == (5, 10)
    assert c.replan_period_s == 0.8 and c.robot_speed == 2.0 and c.speed_cells == pytest.approx(5.0)
    # features on the small profile's scale: one sensor range is the same normalised length
    assert c.sensor_range / c.coord_scale == pytest.approx(SMALL.sensor_range / SMALL.coord_scale)
    # ... and a frontier of one sensor range has the same normalised utility
    blocks_small = SMALL.sensor_range / SMALL.frontier_block
    blocks_large = c.sensor_range / c.frontier_block
    assert blocks_large / c.utility_scale == pytest.approx(blocks_small / SMALL.utility_scale)
    assert c.utility_range / c.sensor_range == pytest.approx(SMALL.utility_range / SMALL.sensor_range)
    # ... but the cut-off stays below a 2 m corridor end (5 cells of frontier)
    assert c.frontier_block == 1 and c.utility_threshold < 2.0 / c.resolution
    assert c.done_explored_ratio == 0.99
    # every field is documented by a default: the dict round-trips
    assert SimConfig(**{**c.to_dict(), "node_grid": tuple(c.node_grid)}) == c
    assert {f.name for f in dataclasses.fields(SimConfig)} >= {
        "name", "resolution", "k_sparse", "sparse_radius", "replan_period_s", "robot_speed"}


# ------------------------------------------------------------------------------------------
# office


def test_office_size_resolution_and_specs(offices):
    for s, m in enumerate(offices):
        assert m.name == f"office:{s}"
        assert m.shape == (250, 325)  # 100 m x 130 m at 0.4 m
        assert m.width * m.resolution >= 130 and m.height * m.resolution >= 100
        assert m.resolution == 0.4 and tuple(m.origin) == (0.0, 0.0)
        assert 0.38 <= m.free.mean() <= 0.62
    assert "office" in GENERATORS and "forest" in GENERATORS
    assert list_map_specs("office", 10) == [f"office:{i}" for i in range(10)]
    assert list_map_specs("forest:5-7:tree_density=1") == [
        "forest:5:tree_density=1", "forest:6:tree_density=1", "forest:7:tree_density=1"]


def test_office_deterministic(offices):
    a = generate_office(0)
    assert np.array_equal(a.free, offices[0].free) and a.start == offices[0].start
    assert not np.array_equal(offices[0].free, offices[1].free)


def test_office_connected_and_start_in_corridor(offices):
    for m in offices:
        assert ndimage.label(m.free, structure=EIGHT)[1] == 1
        assert ndimage.label(m.free)[1] == 1  # 4-connected too: no diagonal-only squeezes
        x, y = m.start
        assert m.free[y, x]
        # in a corridor: 2 m (5 cells) free across it on one axis
        assert m.free[y, x - 2:x + 3].all() or m.free[y - 2:y + 3, x].all()
        # on the 2 m node lattice however it is rounded (s/2 + i*s = 7.5, 17.5, ... -> 8, 18)
        assert x % 10 == 8 and y % 10 == 8
        assert not m.free[0].any() and not m.free[-1].any()
        assert not m.free[:, 0].any() and not m.free[:, -1].any()


def test_office_rooms_have_doors(offices):
    xs = [f for f, _ in _lattice_pairs(0, 400, 5.0)] + [c for _, c in _lattice_pairs(0, 400, 5.0)]
    lattice = np.zeros(400, dtype=bool)
    lattice[xs] = True
    for m in offices:
        rooms, doors = m.meta["rooms"], m.meta["doors"]
        assert len(rooms) >= 50 and len(doors) >= len(rooms)
        assert "open" in m.meta["room_kinds"] or m.meta["furniture"] > 0
        labels, _ = ndimage.label(m.free)
        main = labels[m.start[1], m.start[0]]
        for x0, x1, y0, y1 in doors:
            assert m.free[y0:y1 + 1, x0:x1 + 1].all()
            if y0 == y1:  # a door in a horizontal wall: free on both sides of it
                width = x1 - x0 + 1
                assert m.free[y0 - 1, x0:x1 + 1].all() and m.free[y0 + 1, x0:x1 + 1].all()
                assert lattice[x0:x1 + 1].any()  # holds a 2 m lattice line
            else:
                width = y1 - y0 + 1
                assert m.free[y0:y1 + 1, x0 - 1].all() and m.free[y0:y1 + 1, x0 + 1].all()
                assert lattice[y0:y1 + 1].any()
            assert 2 <= width <= 15
        door_mask = np.zeros(m.shape, dtype=bool)
        for x0, x1, y0, y1 in doors:
            door_mask[y0:y1 + 1, x0:x1 + 1] = True
        for x0, x1, y0, y1 in rooms:
            # reachable, and entered through a door in its own walls
            assert (labels[y0:y1 + 1, x0:x1 + 1] == main).any()
            ring = door_mask[y0 - 1:y1 + 2, x0 - 1:x1 + 2].copy()
            ring[1:-1, 1:-1] = False
            assert ring.any()
        # ordinary doors are 0.8-1.2 m
        small = [max(x1 - x0, y1 - y0) + 1 for x0, x1, y0, y1 in doors]
        assert sum(2 <= w <= 3 for w in small) >= 0.7 * len(small)


def test_office_knobs_via_spec():
    m = load_map("office:3:clutter=0,open_plan_prob=0,width_m=70,height_m=50")
    assert m.shape == (125, 175) and m.meta["furniture"] == 0
    assert "open" not in m.meta["room_kinds"]
    assert m.meta["knobs"]["clutter"] == 0
    assert m.name == "office:3:clutter=0,open_plan_prob=0,width_m=70,height_m=50"
    assert ndimage.label(m.free, structure=EIGHT)[1] == 1
    w = load_map("office:3:corridor_width=3,door_width=1.2,open_plan_prob=0")
    assert w.meta["knobs"]["corridor_width"] == (3.0, 3.0)
    assert {max(x1 - x0, y1 - y0) + 1 for x0, x1, y0, y1 in w.meta["doors"]} == {3}
    free = load_map("office:3:door_lattice=0")
    assert free.meta["knobs"]["door_lattice"] == 0
    with pytest.raises(MapError, match="unknown knob"):
        load_map("office:1:nope=3")
    with pytest.raises(MapError, match="loop_prob"):
        generate_office(1, loop_prob=1.5)
    with pytest.raises(MapError, match="corridors"):
        generate_office(1, width_m=20, height_m=20, corridors_x=6)


# ------------------------------------------------------------------------------------------
# forest


def test_forest_size_connected_start(forests):
    for s, m in enumerate(forests):
        assert m.name == f"forest:{s}" and m.shape == (375, 375) and m.resolution == 0.4
        assert tuple(m.origin) == (0.0, 0.0)
        assert ndimage.label(m.free, structure=EIGHT)[1] == 1 and ndimage.label(m.free)[1] == 1
        x, y = m.start
        assert m.free[y - 3:y + 4, x - 3:x + 4].all()  # >= 1.5 m clearance
        assert x % 10 == 8 and y % 10 == 8  # a node of the 2 m lattice
        assert not m.free[0].any() and not m.free[:, -1].any()
        assert 0.85 <= m.free.mean() <= 0.99  # open ground with trunks and bushes
        assert m.meta["trees"] > 500 and m.meta["bushes"] > 100
    a = generate_forest(1)
    assert np.array_equal(a.free, forests[1].free) and a.start == forests[1].start
    assert not np.array_equal(forests[0].free, forests[1].free)


def test_forest_knobs():
    bare = load_map("forest:2:tree_density=0,bush_density=0,width_m=40,height_m=30")
    assert bare.shape == (75, 100) and bare.free.sum() == 73 * 98
    dense = load_map("forest:2:tree_density=8")
    assert dense.free.mean() < load_map("forest:2").free.mean()
    assert ndimage.label(dense.free, structure=EIGHT)[1] == 1
    with pytest.raises(MapError, match="patchiness"):
        generate_forest(0, patchiness=2)
    with pytest.raises(MapError, match="seed"):
        generate_forest(-1)


# ------------------------------------------------------------------------------------------
# the simulator on a large map


def test_explorer_smoke_large_profile():
    from deepexplore.planners import make_planner
    from deepexplore.sim import Explorer

    sim = Explorer(load_map("office:0"), PROFILES["large"])
    assert sim.graph.n > 1 and sim.explored_ratio > 0
    planner = make_planner("nearest")
    planner.reset(sim)
    for _ in range(4):
        target = planner.plan(sim)
        if target is None:
            break
        sim.move_to(int(target))
    assert sim.steps >= 1 and sim.graph.n > 1
    obs = sim.observation()
    assert obs["node_features"][:, :2].max() <= max(sim.map.shape) / 400.0


def test_large_dense_graph_covers_office():
    """Every room is observable from the ground-truth dense graph's reachable nodes."""
    from deepexplore.graph.lattice import LatticeGraph, lattice_axes
    from deepexplore.sensing.belief import FREE, ground_truth_belief, new_belief
    from deepexplore.sensing.lidar import scan
    from deepexplore.sim.explorer import reachable_free

    cfg = PROFILES["large"]
    xs, _ = lattice_axes((250, 325), cfg)
    assert set(np.diff(xs).tolist()) == {5}
    m = load_map("office:1")
    reach = reachable_free(m)
    g = LatticeGraph(m.shape, m.start, cfg)
    g.rebuild(ground_truth_belief(reach))
    order = breadth_first_order(g.adjacency(), 0, directed=True, return_predecessors=False)
    belief = new_belief(m.shape)
    for i in order:
        scan(belief, m.free, reach, tuple(g.coords[i]), cfg.sensor_range, cfg.num_rays, cfg.max_wall_cells)
    assert ((belief == FREE) & reach).sum() >= 0.99 * reach.sum()
