"""Anchor nodes: the episode loop's rescue when the lattice graph misses a reachable frontier."""

from __future__ import annotations

import numpy as np
import pytest

from _reference import assert_same_csr, edge_length_matrix
from deepexplore.config import PROFILES
from deepexplore.graph.anchors import anchor_frontier, string_pull
from deepexplore.graph.informative import InformativeGraph
from deepexplore.maps import GridMap, load_map
from deepexplore.planners import make_planner
from deepexplore.sensing.belief import FREE, ground_truth_belief
from deepexplore.sensing.frontiers import FrontierMap
from deepexplore.sensing.raycast import segment_clear
from deepexplore.sensing.reach import edge_cells, grid_path, grid_reach
from deepexplore.sim import Explorer, play_episode, reachable_free
from deepexplore.sim.episode import make_explorer

LARGE = PROFILES["large"]
#: A real-style floor: doors anywhere (not on the 2 m node lattice), drawn at 0.05 m and
#: resampled to the large profile's 0.4 m cells, so walls fall across cell boundaries.
FLOOR = "office:1:door_lattice=0:width_m=30:height_m=24:resolution=0.05"


def two_rooms(door_x: int = 9) -> GridMap:
    """Two rooms at 0.4 m joined by a door two cells wide through a wall four cells thick, at
    columns ``door_x``, ``door_x + 1`` (off the lattice's columns 2, 7, 12, ... by default):
    a lidar sees little through it, and no straight edge between lattice nodes passes it."""
    free = np.zeros((30, 40), dtype=bool)
    free[1:10, 1:39] = True
    free[14:29, 1:39] = True
    free[10:14, door_x:door_x + 2] = True
    return GridMap(free, (2, 2), resolution=0.4, name="two-rooms")


def test_grid_reach_is_four_connected_and_paths_follow_parents():
    belief = np.full((5, 5), FREE, dtype=np.uint8)
    belief[1, :] = 1
    belief[1, 4] = FREE
    belief[3, 0] = 1
    dist, parent = grid_reach(belief, 0, 0)
    assert dist[0, 0] == 0 and dist[2, 4] == 6 and dist[3, 0] == -1
    path = grid_path(parent, belief.shape, (0, 4))
    assert path[0].tolist() == [0, 0] and path[-1].tolist() == [0, 4]
    assert (np.abs(np.diff(path, axis=0)).sum(axis=1) == 1).all()  # 4-neighbour steps
    diagonal = np.full((2, 2), 1, dtype=np.uint8)
    diagonal[0, 0] = diagonal[1, 1] = FREE
    assert grid_reach(diagonal, 0, 0)[0][1, 1] == -1  # a zero-width gap


def test_edge_cells_touch_unknown():
    belief = np.full((4, 4), FREE, dtype=np.uint8)
    belief[:, 3] = 127
    dist, _ = grid_reach(belief, 0, 0)
    assert sorted(map(tuple, edge_cells(belief, dist).tolist())) == [(2, 0), (2, 1), (2, 2), (2, 3)]


def test_string_pull_keeps_sight_and_length():
    belief = np.full((10, 10), FREE, dtype=np.uint8)
    path = np.array([[x, 0] for x in range(10)])
    kept = string_pull(belief, path, 3.0)
    assert kept[-1].tolist() == [9, 0] and len(kept) == 3
    points = np.vstack([[0, 0], kept])
    assert (np.hypot(*np.diff(points, axis=0).T) <= 3.0).all()


def test_reachable_area_is_four_connected_on_metric_maps():
    free = np.zeros((6, 6), dtype=bool)
    free[1:3, 1:3] = True
    free[3:5, 3:5] = True  # touches the first square only at a corner
    m = GridMap(free, (1, 1), resolution=0.4)
    assert reachable_free(m).sum() == 8 and reachable_free(m, 4).sum() == 4
    assert Explorer(m, LARGE).num_reachable == 4
    with pytest.raises(ValueError, match="connectivity must be 4 or 8"):
        reachable_free(m, 6)


def test_lattice_misses_the_door_and_the_rescue_goes_through():
    m = two_rooms()
    g = InformativeGraph(m.shape, m.start, LARGE)
    g.rebuild(ground_truth_belief(m.free))  # the whole map known: the lattice alone
    lower = g.coords[: g.n, 1] > 10
    dist, _ = g.shortest_paths(0)
    assert lower.any() and not np.isfinite(dist[: g.n][lower]).any(), "the lattice should miss the door"
    sim = Explorer(m, LARGE.with_(connect_gaps=False))
    result = play_episode(sim, make_planner("nearest"), fallback=make_planner("nearest"))
    assert result.end_reason == "done" and result.explored >= 0.99
    assert result.rescues >= 1 and sim.graph.num_anchors >= 1
    assert result.record()["rescues"] == result.rescues
    # The decision path (sim.stepper.decide): after the rescue anchors the door, the planner is
    # asked again and chooses on the anchored graph, so its decisions stay its own.
    assert result.record()["fallback_decisions"] == result.fallback_decisions == 0


def test_in_continuous_motion_the_rescue_anchors_the_door_and_the_planner_chooses_again():
    """The continuous loop decides by the same path (sim.stepper.decide): at a node where the
    planner finds nothing, the rescue lays the door's anchors and the planner is asked again,
    so the decisions stay the planner's."""
    sim = make_explorer(two_rooms(), LARGE.with_(connect_gaps=False), motion="continuous")
    result = play_episode(sim, make_planner("nearest"), fallback=make_planner("nearest"))
    assert result.end_reason == "done" and result.explored >= 0.99
    assert result.rescues >= 1 and sim.graph.num_anchors >= 1
    assert result.fallback_decisions == 0


def test_the_door_becomes_graph_nodes_that_the_planner_chooses():
    """With ``connect_gaps`` (the large profile's default) the door off the lattice is joined by
    anchors as soon as the room behind it is seen: the planner drives through it itself."""
    sim = Explorer(two_rooms(), LARGE)
    result = play_episode(sim, make_planner("nearest"), fallback=make_planner("nearest"))
    assert result.end_reason == "done" and result.explored >= 0.99
    assert result.gap_anchors >= 1 and result.rescues == 0 and result.fallback_decisions == 0
    lower = sim.graph.coords[: sim.graph.n, 1] > 10
    dist, _ = sim.graph.shortest_paths(0)
    assert lower.any() and np.isfinite(dist[: sim.graph.n][lower]).all()


def test_anchors_keep_every_edge_and_every_edge_is_clear_its_own_way():
    sim = Explorer(two_rooms(), LARGE)
    g = sim.graph
    before = g.edge_set_by_key()
    node = sim.anchor_frontier()
    assert node is not None and g.num_anchors >= 1
    assert before <= g.edge_set_by_key()
    dist, _ = g.shortest_paths(sim.current)
    assert np.isfinite(dist[node])
    for i, j in g.edges():
        assert segment_clear(sim.belief, *g.coords[i], *g.coords[j])
        assert g.is_neighbour(int(i), int(j))


def test_every_edge_of_a_graph_with_anchors_is_a_neighbour_slot():
    """A lattice node reaches an anchor only by the anchor's reverse edge; the neighbour slots
    that a policy chooses among hold those edges too (past k where the row is full), so the
    door anchor the rescue lays is a choice from the lattice node beside it."""
    sim = make_explorer(load_map(FLOOR), LARGE, motion="discrete")
    play_episode(sim, make_planner("nearest"), fallback=make_planner("nearest"))
    g = sim.graph
    assert len(g._back) > 0
    neighbors, mask = g.neighbour_arrays()
    assert neighbors.shape == mask.shape and neighbors.shape[0] == g.n and neighbors.shape[1] >= g.k
    for i in range(g.n):
        slots = neighbors[i][mask[i]]
        assert len(set(slots.tolist())) == len(slots), "a neighbour appears in one slot"
        assert set(slots.tolist()) == set(g.out_neighbours(i).tolist())
    reverse_only = {(j, a) for j, a in g._back.tolist() if not g.edge_ok[j, :g.knn_count[j]][
        g.knn[j, :g.knn_count[j]] == a].any()}
    assert reverse_only, "the floor should have lattice nodes that reach an anchor by its reverse edge alone"
    # Without anchors the slots are the k-NN slots alone, k wide.
    m = two_rooms()
    bare = InformativeGraph(m.shape, m.start, LARGE)
    bare.rebuild(ground_truth_belief(m.free))
    assert bare.neighbour_arrays()[0].shape == (bare.n, bare.k)


def test_incremental_graph_with_anchors_equals_a_rebuild():
    sim = make_explorer(load_map(FLOOR), LARGE, motion="discrete")
    result = play_episode(sim, make_planner("nearest"), fallback=make_planner("nearest"))
    g = sim.graph
    assert result.gap_anchors > 0 and g.num_anchors > 0
    anchors = g.coords[: g.n][g.keys[: g.n] > g.num_lattice]
    ref = InformativeGraph(sim.map.shape, sim.map.start, sim.config)
    ref.add_anchors(sim.belief, anchors)
    ref.visited_keys[:] = g.visited_keys
    ref.rebuild_all(sim.belief, FrontierMap(sim.belief, sim.config.frontier_block))
    assert ref.state_by_key() == g.state_by_key()
    # The reverse anchor edges are in the edge-length matrix, as in the edge list.
    assert len(g._back) > 0
    assert_same_csr(g.adjacency(), edge_length_matrix(g))
    # ... and in the observation's path lengths, equal to the shortest-path distances.
    np.testing.assert_array_equal(g.path_lengths(sim.current), g.shortest_paths(sim.current)[0])


def test_anchor_frontier_is_none_when_nothing_is_left():
    belief = np.full((8, 8), FREE, dtype=np.uint8)
    g = InformativeGraph(belief.shape, (3, 3), LARGE)
    fm = FrontierMap(belief, 1)
    g.update_all(belief, fm, (0, 7, 0, 7))
    assert anchor_frontier(g, belief, fm, (3, 3), 0, 5.0) is None


def test_anchor_cells_are_checked():
    belief = np.full((8, 8), 127, dtype=np.uint8)
    belief[3, 3] = FREE
    g = InformativeGraph(belief.shape, (3, 3), LARGE)
    with pytest.raises(ValueError, match="known free"):
        g.add_anchors(belief, np.array([[4, 4]]))
    with pytest.raises(ValueError, match="must lie in the 8 x 8 map"):
        g.add_anchors(belief, np.array([[9, 1]]))


@pytest.mark.parametrize("planner", ["nearest", "utility", "hierarchical", "drl"])
def test_every_planner_completes_a_real_style_floor(planner):
    """Doors off the lattice at 0.05 m, resampled: without the rescue nearest and drl end
    ``no_target`` at 88 % here."""
    sim = make_explorer(load_map(FLOOR), LARGE)
    result = play_episode(sim, make_planner(planner), fallback=make_planner("nearest"))
    assert result.end_reason == "done" and result.success and result.explored >= 0.99


def slam_artifacts(m: GridMap, seed: int = 0) -> GridMap:
    """``m`` (a fine map) with what a saved SLAM map shows: speckle (single occupied cells in
    free space), unknown holes inside rooms (not free in the map), and thin free streaks
    from the walls into the unknown outside (lidar returns through windows)."""
    rng = np.random.default_rng(seed)
    free = m.free.copy()
    ys, xs = np.nonzero(free)
    pick = rng.choice(len(ys), size=len(ys) // 500, replace=False)
    free[ys[pick], xs[pick]] = False  # speckle
    for i in rng.choice(len(ys), size=40, replace=False):  # holes up to 0.3 m
        r = int(rng.integers(1, 4))
        free[max(0, ys[i] - r):ys[i] + r, max(0, xs[i] - r):xs[i] + r] = False
    h, w = free.shape
    for _ in range(30):  # one-cell streaks, anywhere: a wall never opens when they cross one
        y, x0 = int(rng.integers(0, h)), int(rng.integers(0, w - 60))
        free[y, x0:x0 + 60] = True
    x, y = m.start
    free[y, x] = True
    return GridMap(free, m.start, resolution=m.resolution, origin=m.origin, name=m.name + "+slam")


@pytest.mark.parametrize("planner", ["nearest"])
def test_a_floor_with_slam_artifacts_is_completed(planner):
    sim = make_explorer(slam_artifacts(load_map(FLOOR)), LARGE)
    result = play_episode(sim, make_planner(planner), fallback=make_planner("nearest"))
    assert result.end_reason == "done" and result.explored >= 0.99
