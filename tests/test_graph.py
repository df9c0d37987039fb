"""Tests for deepexplore.graph: incremental = rebuild, collision-free edges, k-NN, utility, GT graph."""

from __future__ import annotations

import numpy as np
import pytest

from _reference import assert_same_csr, edge_length_matrix
from _reference import bresenham_cells as walk_cells
from deepexplore.config import SMALL, SimConfig
from deepexplore.graph import GroundTruthGraph, InformativeGraph, LatticeGraph, lattice_axes
from deepexplore.graph.informative import NODE_FEATURES, PATH_DISTANCE_CAP
from deepexplore.maps import GridMap, generate_dungeon
from deepexplore.sensing import FREE, OCCUPIED, FrontierMap, segment_clear
from deepexplore.sim import Explorer

CUSTOM = SimConfig(node_spacing=12, k_neighbors=8, sensor_range=50.0)


# --------------------------------------------------------------------------- helpers


def rebuilt(sim: Explorer) -> InformativeGraph:
    """A fresh graph with the same visited keys, built from scratch on the sim's belief."""
    g = InformativeGraph(sim.map.shape, sim.map.start, sim.config)
    g.visited_keys[:] = sim.graph.visited_keys
    g.rebuild_all(sim.belief, FrontierMap(sim.belief, sim.config.frontier_block))
    return g


def assert_same_state(a: dict, b: dict, where: str) -> None:
    for key in ("nodes", "edges", "utility", "visible"):
        if a[key] != b[key]:
            if isinstance(a[key], dict):
                diff = {k: (a[key].get(k), b[key].get(k)) for k in set(a[key]) | set(b[key])
                        if a[key].get(k) != b[key].get(k)}
            else:
                diff = {"only incremental": sorted(a[key] - b[key])[:10],
                        "only rebuild": sorted(b[key] - a[key])[:10]}
            raise AssertionError(f"{where}: {key} differ: {str(diff)[:800]}")


def random_walk(sim: Explorer, rng: np.random.Generator, steps: int, check=None) -> None:
    """Move to random valid neighbours (never staying put), calling ``check`` after each step."""
    for step in range(steps):
        nbrs = sim.neighbour_nodes()
        nbrs = nbrs[nbrs != sim.current]
        assert len(nbrs) > 0, "robot stuck: no neighbour but itself"
        sim.move_to(int(rng.choice(nbrs)))
        if check is not None:
            check(sim, step)


def brute_force_knn(coords: np.ndarray, keys: np.ndarray, k: int) -> list[list[int]]:
    """Per node, the keys of its k nearest nodes (itself included), ties broken by key."""
    out = []
    for i in range(len(coords)):
        d2 = ((coords - coords[i]) ** 2).sum(1)
        order = sorted(range(len(coords)), key=lambda j: (int(d2[j]), int(keys[j])))
        out.append([int(keys[j]) for j in order[:k]])
    return out


def check_knn(g: LatticeGraph) -> None:
    n = g.n
    want = brute_force_knn(g.coords[:n], g.keys[:n], g.k)
    for i in range(n):
        c = int(g.knn_count[i])
        assert c == min(g.k, n)
        got = g.keys[g.knn[i, :c]].tolist()
        assert got == want[i], f"node key {g.keys[i]}: k-NN {got} != brute force {want[i]}"


def check_edges_clear(g: LatticeGraph, belief: np.ndarray) -> int:
    e = g.edges()
    for i, j in e:
        (xi, yi), (xj, yj) = g.coords[i], g.coords[j]
        assert segment_clear(belief, xi, yi, xj, yj)
        cells = walk_cells(int(xi), int(yi), int(xj), int(yj))
        # Every cell of the segment, the end (a node, known free) included, is known free.
        bad = [(x, y) for x, y in cells if belief[y, x] != FREE]
        assert not bad, f"edge {tuple(g.coords[i])}->{tuple(g.coords[j])} crosses non-free cells {bad[:5]}"
    return len(e)


def check_nodes(g: LatticeGraph, belief: np.ndarray, start: tuple[int, int], config: SimConfig) -> None:
    xs, ys = lattice_axes(belief.shape, config)
    want = {(int(x), int(y)) for y in ys for x in xs if belief[y, x] == FREE} | {tuple(start)}
    got = [tuple(c) for c in g.coords[: g.n].tolist()]
    assert len(got) == len(set(got)), "duplicate nodes"
    assert set(got) == want
    # Keys are lattice indices (row-major), the start has its own key when off the lattice.
    for (x, y), key in zip(got, g.keys[: g.n].tolist(), strict=True):
        if (x, y) == tuple(start) and key == g.num_lattice:
            assert g.key_of(x, y) == -1
            continue
        r, c = np.searchsorted(ys, y), np.searchsorted(xs, x)
        assert key == r * len(xs) + c


def brute_force_utility(g: InformativeGraph, belief: np.ndarray, frontiers: FrontierMap,
                        config: SimConfig) -> tuple[list[int], list[int]]:
    pts = frontiers.points()
    r = config.utility_range
    util, vis = [], []
    for i in range(g.n):
        if g.visited_keys[g.keys[i]]:
            util.append(0)
            vis.append(0)
            continue
        x, y = g.coords[i]
        count = 0
        for fx, fy in pts:
            if (fx - x) ** 2 + (fy - y) ** 2 < r * r and segment_clear(belief, x, y, fx, fy):
                count += 1
        vis.append(count)
        util.append(count if count > config.utility_threshold else 0)
    return util, vis


def small_map(seed: int) -> GridMap:
    """A 400 x 304 generated map (not the paper's size) for the custom config."""
    return generate_dungeon(seed, width=400, height=304, room_count=(4, 6))


# --------------------------------------------------------------------------- incremental = rebuild
def check_sim_consistent(sim: Explorer, where: str) -> None:
    """Incremental graph = rebuild; incremental frontiers and explored count = recomputation."""
    assert_same_state(sim.graph.state_by_key(), rebuilt(sim).state_by_key(), where)
    fresh = FrontierMap(sim.belief, sim.config.frontier_block)
    np.testing.assert_array_equal(sim.frontiers.frontier, fresh.frontier, err_msg=where)
    assert sim.known_reachable == int(((sim.belief == FREE) & sim.reachable).sum()), where


@pytest.mark.parametrize("seed,steps", [(0, 45), (1, 60), (4, 30), (9, 40), (13, 50), (17, 60),
                                        (28, 35), (31, 55)])
def test_incremental_equals_rebuild_random_walk(seed, steps):
    gm = generate_dungeon(seed)
    sim = Explorer(gm, SMALL)
    rng = np.random.default_rng(100 + seed)
    check_sim_consistent(sim, f"seed {seed} start")
    grew = []

    def check(sim, step):
        check_sim_consistent(sim, f"seed {seed} step {step}")
        grew.append(sim.graph.n)

    random_walk(sim, rng, steps, check)
    assert grew[-1] > grew[0], "the walk explored nothing; the test would be vacuous"


@pytest.mark.parametrize("seed", [40, 41])
def test_incremental_equals_rebuild_full_episode(seed):
    """Nearest-frontier episodes to the end: large graphs and late-episode states."""
    from deepexplore.planners import NearestFrontierPlanner

    sim = Explorer(generate_dungeon(seed), SMALL)
    planner = NearestFrontierPlanner()
    planner.reset(sim)
    while not sim.done and sim.steps < 256:
        sim.move_to(int(planner.plan(sim)))
        check_sim_consistent(sim, f"nearest seed {seed} step {sim.steps}")
    assert sim.done and sim.graph.n > 150


def handmade_map(h: int = 250, w: int = 333, start=(40, 40)) -> GridMap:
    """Rooms, a corridor and a pillar on an odd-sized map (no 16-cell grid, no 4-cell blocks)."""
    free = np.zeros((h, w), dtype=bool)
    free[5:100, 5:120] = True
    free[5:100, 150:327] = True
    free[130:244, 5:327] = True
    free[40:60, 120:150] = True  # door between the top rooms
    free[100:130, 250:270] = True  # corridor down
    free[170:200, 100:220] = False  # a pillar
    return GridMap(free=free, start=start, name="handmade")


@pytest.mark.parametrize("config,start,on_lattice", [
    (SMALL, (40, 40), False),
    (CUSTOM, (42, 42), True),  # on the 12-cell lattice: the start node is a lattice node
    (SMALL.with_(k_neighbors=5, sensor_range=40.0, frontier_block=3), (33, 77), False),
])
def test_incremental_equals_rebuild_handmade(config, start, on_lattice):
    gm = handmade_map(start=start)
    sim = Explorer(gm, config)
    g = sim.graph
    assert (g.key_of(*start) >= 0) == on_lattice
    assert g.extra_key == (g.key_of(*start) if on_lattice else g.num_lattice)
    rng = np.random.default_rng(1)

    def check(sim, step):
        check_sim_consistent(sim, f"handmade step {step}")

    random_walk(sim, rng, 50, check)
    check_nodes(sim.graph, sim.belief, start, config)
    check_knn(sim.graph)
    check_edges_clear(sim.graph, sim.belief)
    # The start appears once, whether or not it is a lattice point.
    coords = [tuple(c) for c in sim.graph.coords[: sim.graph.n].tolist()]
    assert coords.count(start) == 1


@pytest.mark.parametrize("seed", [2, 5])
def test_incremental_equals_rebuild_custom_config(seed):
    gm = small_map(seed)
    assert gm.shape == (304, 400)
    sim = Explorer(gm, CUSTOM)
    rng = np.random.default_rng(seed)

    def check(sim, step):
        assert_same_state(sim.graph.state_by_key(), rebuilt(sim).state_by_key(), f"custom {seed} step {step}")

    random_walk(sim, rng, 40, check)
    g = sim.graph
    assert g.k == 8
    assert np.all(np.diff(g.xs) == 12) and g.xs[0] == 6  # spacing, not the 30 x 30 lattice
    check_nodes(g, sim.belief, gm.start, CUSTOM)
    check_knn(g)
    check_edges_clear(g, sim.belief)
    util, vis = brute_force_utility(g, sim.belief, sim.frontiers, CUSTOM)
    assert g.utility[: g.n].tolist() == util
    assert g.visible_frontiers[: g.n].tolist() == vis


def test_rebuild_equality_can_fail():
    """A graph that is not updated after a scan differs from the rebuild (the check has teeth)."""
    gm = generate_dungeon(0)
    sim = Explorer(gm, SMALL)
    stale = InformativeGraph(gm.shape, gm.start, SMALL)
    stale.rebuild_all(sim.belief, sim.frontiers)
    random_walk(sim, np.random.default_rng(0), 5)
    stale.visited_keys[:] = sim.graph.visited_keys
    with pytest.raises(AssertionError):
        assert_same_state(stale.state_by_key(), rebuilt(sim).state_by_key(), "stale")


# --------------------------------------------------------------------------- structure
@pytest.fixture(scope="module")
def explored_states():
    """A few (sim snapshot) states along random walks on generated maps."""
    states = []
    for seed in (3, 7):
        sim = Explorer(generate_dungeon(seed), SMALL)
        rng = np.random.default_rng(seed)
        for _ in range(3):
            random_walk(sim, rng, 12)
            g = sim.graph
            states.append((seed, sim.belief.copy(), FrontierMap(sim.belief, 4), g, sim.map.start,
                           g.state_by_key(), {"keys": g.keys[: g.n].copy(), "coords": g.coords[: g.n].copy(),
                                              "knn": g.knn[: g.n].copy(), "knn_count": g.knn_count[: g.n].copy(),
                                              "edge_ok": g.edge_ok[: g.n].copy(),
                                              "visited_keys": g.visited_keys.copy(),
                                              "utility": g.utility[: g.n].copy(),
                                              "visible": g.visible_frontiers[: g.n].copy()}))
    return states


def _frozen_graph(belief, start, snap) -> InformativeGraph:
    """Rebuild the graph that a snapshot belongs to (the live one keeps moving)."""
    g = InformativeGraph(belief.shape, start, SMALL)
    g.visited_keys[:] = snap["visited_keys"]
    g.rebuild_all(belief, FrontierMap(belief, 4))
    return g


def test_snapshots_match_rebuild(explored_states):
    for seed, belief, _fm, _, start, state, snap in explored_states:
        g = _frozen_graph(belief, start, snap)
        assert_same_state(state, g.state_by_key(), f"snapshot seed {seed}")


def test_edges_collision_free(explored_states):
    total = 0
    for _, belief, _, _, start, _, snap in explored_states:
        total += check_edges_clear(_frozen_graph(belief, start, snap), belief)
    assert total > 500


def test_edges_blocked_by_walls_are_absent(explored_states):
    """The converse: a k-NN slot whose segment is clear is an edge, a blocked one is not."""
    for _, belief, _, _, start, _, snap in explored_states:
        g = _frozen_graph(belief, start, snap)
        blocked = 0
        for i in range(g.n):
            for s in range(g.knn_count[i]):
                j = g.knn[i, s]
                clear = segment_clear(belief, *g.coords[i], *g.coords[j])
                assert bool(g.edge_ok[i, s]) == clear
                blocked += not clear
        assert blocked > 0


def test_adjacency_is_the_edge_list_with_its_lengths(explored_states):
    """The kernel-built edge-length matrix equals the numpy one entry for entry, so shortest
    paths (and their tie-breaking) are those of the edge list."""
    for _, belief, _, live, start, _, snap in explored_states:
        g = _frozen_graph(belief, start, snap)
        assert_same_csr(g.adjacency(), edge_length_matrix(g))
        assert_same_csr(live.adjacency(), edge_length_matrix(live))


def test_path_lengths_are_the_shortest_path_distances_bit_for_bit(explored_states):
    """The numba Dijkstra behind the observation's path feature gives scipy's distances
    exactly (unreachable nodes included), from every source of every explored state."""
    for _, belief, _, _, start, _, snap in explored_states:
        g = _frozen_graph(belief, start, snap)
        assert g.n > 20
        for source in range(g.n):
            np.testing.assert_array_equal(g.path_lengths(source), g.shortest_paths(source)[0])


def test_node_set(explored_states):
    for _, belief, _, _, start, _, snap in explored_states:
        check_nodes(_frozen_graph(belief, start, snap), belief, start, SMALL)


def test_knn_brute_force(explored_states):
    for _, belief, _, _, start, _, snap in explored_states:
        check_knn(_frozen_graph(belief, start, snap))


def test_knn_ties_broken_by_key():
    """On an open lattice, equidistant neighbours come in key order, not discovery order."""
    free = np.ones((100, 100), dtype=bool)
    belief = np.where(free, FREE, 1).astype(np.uint8)
    cfg = SimConfig(node_spacing=10, k_neighbors=9)
    g = LatticeGraph(free.shape, (55, 55), cfg)
    # Discover the nodes in a scrambled order of boxes, then compare with brute force.
    rng = np.random.default_rng(0)
    for _ in range(12):
        x0, y0 = rng.integers(0, 100, 2)
        g.update(belief, (int(x0), int(min(99, x0 + 30)), int(y0), int(min(99, y0 + 30))))
    g.update(belief, (0, 99, 0, 99))
    check_knn(g)
    centre = g.index_of_key[g.key_of(45, 45)]
    nb = [tuple(g.coords[j]) for j in g.knn[centre, :9]]
    # itself, then the 4 axis neighbours (distance 10) ... in key (row-major) order.
    assert nb[0] == (45, 45)
    assert nb[1:5] == [(45, 35), (35, 45), (55, 45), (45, 55)]


def test_start_node_selectable():
    gm = generate_dungeon(6)
    sim = Explorer(gm, SMALL)
    g = sim.graph
    assert tuple(g.coords[0]) == gm.start
    random_walk(sim, np.random.default_rng(6), 10)
    g = sim.graph
    pointing = [i for i in range(1, g.n) if g.is_neighbour(i, 0)]
    assert pointing, "no node has the start node as a neighbour"
    # And the robot can actually drive back to the start along the graph.
    dist, _ = g.shortest_paths(sim.current)
    assert np.isfinite(dist[0])
    nbr_arrays, mask = g.neighbour_arrays()
    assert any(0 in nbr_arrays[i][mask[i]] for i in pointing)


def test_utility_brute_force(explored_states):
    nonzero = 0
    for _seed, belief, fm, _, start, _, snap in explored_states:
        g = _frozen_graph(belief, start, snap)
        util, vis = brute_force_utility(g, belief, fm, SMALL)
        assert g.utility[: g.n].tolist() == util
        assert g.visible_frontiers[: g.n].tolist() == vis
        # Snapshots of the live incremental graph agree too.
        assert snap["utility"].tolist() == [util[g.index_of_key[k]] for k in snap["keys"]]
        visited = g.visited
        assert visited.sum() > 1
        assert (g.utility[: g.n][visited] == 0).all()
        u = g.utility[: g.n]
        assert ((u == 0) | (u > SMALL.utility_threshold)).all()
        nonzero += int((u > 0).sum())
        # Some unvisited nodes see a few frontiers but not enough: they are zeroed.
    assert nonzero > 0


def test_utility_brute_force_on_one_cell_frontiers():
    """The large profile's per-cell frontiers (block 1), incremental along a walk, match the
    brute force too, including partial row sets and a map edge in the disk."""
    from deepexplore.config import LARGE
    from deepexplore.maps import load_map
    sim = Explorer(load_map("office:1003:width_m=50,height_m=40"), LARGE)
    rng = np.random.default_rng(3)
    checked = nonzero = 0
    for _ in range(4):
        random_walk(sim, rng, 6)
        g = sim.graph
        util, vis = brute_force_utility(g, sim.belief, sim.frontiers, LARGE)
        assert g.utility[: g.n].tolist() == util
        assert g.visible_frontiers[: g.n].tolist() == vis
        checked += g.n
        nonzero += sum(u > 0 for u in util)
    assert checked > 100 and nonzero > 0


def test_utility_threshold_zeroes_small_counts():
    gm = generate_dungeon(8)
    sim = Explorer(gm, SMALL)
    random_walk(sim, np.random.default_rng(8), 15)
    g = sim.graph
    vis = g.visible_frontiers[: g.n]
    util = g.utility[: g.n]
    small = (vis > 0) & (vis <= SMALL.utility_threshold)
    assert (util[small] == 0).all()
    assert (util[vis > SMALL.utility_threshold] == vis[vis > SMALL.utility_threshold]).all()
    # A higher threshold zeroes more.
    cfg = SMALL.with_(utility_threshold=20)
    g2 = InformativeGraph(gm.shape, gm.start, cfg)
    g2.visited_keys[:] = g.visited_keys
    g2.rebuild_all(sim.belief, sim.frontiers)
    assert (g2.utility[: g2.n] > 0).sum() < (util > 0).sum()


def test_mark_visited_zeroes_and_persists():
    gm = generate_dungeon(3)
    sim = Explorer(gm, SMALL)
    g = sim.graph
    i = int(np.argmax(g.utility[: g.n]))
    assert g.utility[i] > 0
    g.mark_visited(i)
    assert g.utility[i] == 0 and g.visited[i]
    random_walk(sim, np.random.default_rng(3), 3)
    assert sim.graph.visited[i] and sim.graph.utility[i] == 0


# --------------------------------------------------------------------------- other sizes
def test_lattice_axes():
    xs, ys = lattice_axes((480, 640), SMALL)
    assert len(xs) == 30 and len(ys) == 30
    assert xs[0] == 0 and xs[-1] == 639 and ys[-1] == 479
    xs, ys = lattice_axes((304, 400), CUSTOM)
    assert xs.tolist() == list(range(6, 400, 12))
    assert ys.tolist() == list(range(6, 304, 12))
    with pytest.raises(ValueError, match="node_spacing"):
        lattice_axes((10, 10), SimConfig(node_spacing=0))
    with pytest.raises(ValueError, match="node_grid"):
        lattice_axes((10, 10), SimConfig(node_grid=(1, 5)))


def test_non_default_map_and_config_explores():
    """Nothing hard-codes 640 x 480, 80-cell range, 30 x 30 nodes or k = 20."""
    gm = small_map(12)
    sim = Explorer(gm, CUSTOM)
    rng = np.random.default_rng(12)
    random_walk(sim, rng, 30)
    obs = sim.observation()
    n = sim.graph.n
    assert obs["neighbors"].shape == (n, 8)
    assert obs["node_features"].shape == (n, len(NODE_FEATURES))
    assert n > 30
    # The lidar range is the config's: nothing known beyond 51 cells of every visited position.
    yy, xx = np.mgrid[: gm.height, : gm.width]
    near = np.zeros(gm.shape, dtype=bool)
    for x, y in set(sim.trajectory):
        near |= (xx - x) ** 2 + (yy - y) ** 2 <= 51 ** 2
    assert not (sim.belief != 127)[~near].any()
    gt = sim.ground_truth.graph
    assert gt.neighbors.shape[1] == 8


# --------------------------------------------------------------------------- ground truth graph
@pytest.mark.parametrize("seed,config", [(1, SMALL), (4, CUSTOM)])
def test_ground_truth_graph(seed, config):
    gm = generate_dungeon(seed) if config is SMALL else small_map(seed)
    sim = Explorer(gm, config)
    gt = sim.ground_truth.graph
    assert isinstance(gt, GroundTruthGraph)
    xs, ys = lattice_axes(gm.shape, config)
    want = {(int(x), int(y)) for y in ys for x in xs if sim.reachable[y, x]} | {gm.start}
    got = {tuple(c) for c in gt.graph.coords[: gt.n].tolist()}
    assert got == want
    # Its edges are collision-free on the ground truth.
    gt_belief = np.where(sim.reachable, FREE, 1).astype(np.uint8)
    check_edges_clear(gt.graph, gt_belief)
    rng = np.random.default_rng(seed)
    for _step in range(8):
        obs = sim.observation()
        crit = sim.critic_observation(obs)
        g = sim.graph
        cur = int(obs["current"])
        # The critic's current node and action nodes sit where the informative ones do.
        assert tuple(gt.graph.coords[crit["current"]]) == tuple(g.coords[cur]) == sim.position
        nbrs, mask = obs["neighbors"][cur], obs["neighbor_mask"][cur]
        np.testing.assert_array_equal(crit["action_mask"], mask)
        for slot in np.nonzero(mask)[0]:
            assert tuple(gt.graph.coords[crit["action_nodes"][slot]]) == tuple(g.coords[nbrs[slot]])
        # Every informative node has its counterpart, with its utility; the rest is -1.
        feats = crit["node_features"]
        explored = feats[:, 3] == 1
        assert explored.sum() == g.n
        assert (feats[~explored, 2] == -1).all()
        for i in range(g.n):
            j = gt.graph.index_of_key[g.keys[i]]
            assert tuple(gt.graph.coords[j]) == tuple(g.coords[i])
            assert feats[j, 2] == pytest.approx(g.utility[i] / config.utility_scale)
        random_walk(sim, rng, 3)


def test_path_distance_feature():
    """The fifth node feature is the graph path length from the robot, over coord_scale."""
    sim = Explorer(generate_dungeon(4))
    random_walk(sim, np.random.default_rng(4), 25)
    obs = sim.observation()
    scale = sim.config.coord_scale
    f = obs["node_features"][:, NODE_FEATURES.index("path_distance")]
    xy = sim.graph.coords[: sim.graph.n].astype(float)
    straight = np.hypot(*(xy - xy[sim.current]).T) / scale
    assert f[sim.current] == 0
    # Never shorter than the straight line; exactly it for the robot's direct neighbours.
    assert (f >= straight.astype(np.float32) - 1e-6).all() and (f > straight * 1.05).any()
    nbrs = obs["neighbors"][sim.current][obs["neighbor_mask"][sim.current]]
    np.testing.assert_allclose(f[nbrs], straight[nbrs], rtol=1e-6)
    assert f.max() <= PATH_DISTANCE_CAP


def test_path_distance_caps_unreachable_nodes():
    g = InformativeGraph((40, 40), (5, 5), SimConfig(node_grid=(4, 4), k_neighbors=4))
    belief = np.full((40, 40), FREE, np.uint8)
    belief[:, 18:22] = OCCUPIED  # a wall splits the map: the far half is unreachable
    g.rebuild_all(belief, FrontierMap(belief, 4))
    dist, _ = g.shortest_paths(int(g.index_of_key[g.extra_key]))
    from deepexplore.graph.informative import node_features
    feats = node_features(g.coords[: g.n], g.utility[: g.n], g.visited, dist, g.config, np.full(g.n, np.inf))
    f = feats[:, 4]
    assert np.isinf(dist).any() and (f[np.isinf(dist)] == PATH_DISTANCE_CAP).all()
    assert (f[np.isfinite(dist)] < PATH_DISTANCE_CAP).all()
    # No reachable frontier candidate: every node's cost-to-go is the cap.
    assert (feats[:, 5] == PATH_DISTANCE_CAP).all()


def test_frontier_cost_to_go_feature_is_the_utility_planners_objective():
    """The sixth feature: each node's least path length to a reachable frontier candidate minus
    the candidate's frontier length over COST_PER_FRONTIER_CELL, over coord_scale. From the
    robot's node it is utility's objective: its best target's cost, and the next step the utility
    planner takes is a neighbour with the least edge + cost-to-go."""
    from deepexplore.graph.informative import COST_PER_FRONTIER_CELL, frontier_gain
    from deepexplore.planners.utility import UtilityFrontierPlanner

    sim = Explorer(generate_dungeon(4))
    random_walk(sim, np.random.default_rng(4), 25)
    g, cfg = sim.graph, sim.config
    obs = sim.observation()
    f = obs["node_features"][:, NODE_FEATURES.index("frontier_cost_to_go")].astype(np.float64)
    dist, _ = g.shortest_paths(sim.current)
    cand = sim.frontier_candidates(np.isfinite(dist))
    assert len(cand) > 3
    offset = -frontier_gain(g, cand) * sim.frontiers.block / COST_PER_FRONTIER_CELL
    # The brute-force minimum over candidates, from every node.
    from scipy.sparse.csgraph import dijkstra
    d = dijkstra(g.adjacency(), directed=True, indices=cand)  # (C, n)
    want = np.clip((d + offset[:, None]).min(axis=0) / cfg.coord_scale, -PATH_DISTANCE_CAP, PATH_DISTANCE_CAP)
    np.testing.assert_allclose(f, want, rtol=1e-5, atol=1e-6)
    # The utility planner's best target costs potential_scale x the robot's cost-to-go.
    planner = UtilityFrontierPlanner()
    planner.reset(sim)
    ranked, dist, _ = planner.ranked_targets(sim)
    best = int(ranked[0])
    best_cost = dist[best] - frontier_gain(g, np.array([best]))[0] * sim.frontiers.block / COST_PER_FRONTIER_CELL
    robot_ctg = (d[:, sim.current] + offset).min()
    assert best_cost == pytest.approx(robot_ctg)
    # The features of the frontier candidates themselves never exceed their own offset.
    assert (f[cand] <= offset / cfg.coord_scale + 1e-6).all()
