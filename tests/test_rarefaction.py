"""Tests for graph rarefaction (Alg. 1): information kept, reachability, edges, size, paths."""

from __future__ import annotations

import copy
from collections import deque

import numpy as np
import pytest
import torch

from deepexplore.config import SMALL, SimConfig
from deepexplore.graph import InformativeGraph
from deepexplore.graph.informative import NODE_FEATURES
from deepexplore.graph.observation import to_tensors
from deepexplore.graph.rarefaction import SparseGraph, rarefy
from deepexplore.maps import generate_dungeon
from deepexplore.planners import make_planner
from deepexplore.policy.network import PolicyNet
from deepexplore.sensing import FREE, OCCUPIED, FrontierMap, segment_clear
from deepexplore.sim import Explorer

LARGE = SimConfig(node_spacing=8, k_neighbors=8, max_steps=2000)
RADIUS = 48.0  # 0.6 x the 80-cell sensor range, as the paper's 12 m for 20 m
K_SPARSE = 10


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def states():
    """(name, graph copy, belief copy, robot node, dense observation) along nearest-frontier runs."""
    out = []
    runs = [("large-0", generate_dungeon(0, width=1280, height=960), LARGE, (20, 150, 300, 450)),
            ("large-1", generate_dungeon(1, width=1280, height=960), LARGE, (250,)),
            ("small-3", generate_dungeon(3), SMALL, (5, 30)),
            ("small-7", generate_dungeon(7), SMALL, (15,))]
    for name, gm, cfg, snaps in runs:
        sim = Explorer(gm, cfg)
        planner = make_planner("nearest")
        planner.reset(sim)
        for step in range(max(snaps) + 1):
            if step in snaps:
                out.append((f"{name}@{step}", copy.deepcopy(sim.graph), sim.belief.copy(), sim.current,
                            {k: np.array(v) for k, v in sim.observation().items()}))
            if sim.done:
                break
            target = planner.plan(sim)
            if target is None:
                break
            sim.move_to(int(target))
    assert len(out) == 8
    return out


VARIANTS = [(kc, ce) for kc in (True, False) for ce in ("all", "needed")]


@pytest.fixture(scope="module")
def sparse(states):
    """Rarefied graphs of every state and variant: {(state, keep_covered, chain_edges): graph}."""
    return {(name, kc, ce): rarefy(g, belief, cur, RADIUS, K_SPARSE, keep_covered=kc, chain_edges=ce)
            for name, g, belief, cur, _ in states for kc, ce in VARIANTS}


def _each(states, sparse):
    for name, g, belief, cur, obs in states:
        for kc, ce in VARIANTS:
            yield f"{name} chain_edges={ce} keep_covered={kc}", g, belief, cur, obs, sparse[(name, kc, ce)]


def _dense_reachable(g: InformativeGraph, cur: int) -> np.ndarray:
    dist, _ = g.shortest_paths(cur)
    return np.isfinite(dist)


# --------------------------------------------------------------------------- properties
def test_represents_all_information(states, sparse):
    """Every reachable utility node is kept or in line of sight, within radius, of a kept one."""
    for where, g, belief, cur, _, sg in _each(states, sparse):
        n = g.n
        util = g.utility[:n]
        u = np.nonzero((util > 0) & _dense_reachable(g, cur))[0]
        kept = set(sg.nodes.tolist())
        kept_u = [int(i) for i in sg.nodes if util[i] > 0]
        assert set(sg.centres.tolist()) <= set(range(len(sg)))
        for v in u:
            if v in kept:
                continue
            assert not where.endswith("keep_covered=True"), f"{where}: Alg. 1 keeps all of U, {v} missing"
            ok = any(np.hypot(*(g.coords[v] - g.coords[s])) < RADIUS
                     and segment_clear(belief, *g.coords[s], *g.coords[v]) for s in kept_u)
            assert ok, f"{where}: utility node {v} is neither kept nor covered"
        if where.endswith("keep_covered=True"):
            assert set(u.tolist()) <= kept
        assert cur in kept and sg.nodes[sg.current] == cur


def test_every_sparse_node_reachable(states, sparse):
    for where, _, _, _, _, sg in _each(states, sparse):
        adj = [[] for _ in range(len(sg))]
        for i, j in sg.edges().tolist():
            adj[i].append(j)
        seen = {sg.current}
        queue = deque([sg.current])
        while queue:
            for j in adj[queue.popleft()]:
                if j not in seen:
                    seen.add(j)
                    queue.append(j)
        assert len(seen) == len(sg), f"{where}: {len(sg) - len(seen)} sparse nodes unreachable"


def test_edges_collision_free_and_rows_compact(states, sparse):
    for where, g, belief, _, _, sg in _each(states, sparse):
        m = len(sg)
        assert sg.neighbors.shape == sg.neighbor_mask.shape == (m, sg.width)
        assert sg.width >= K_SPARSE
        np.testing.assert_array_equal(sg.coords, g.coords[sg.nodes])
        # Self first, real slots packed to the front, padding zero.
        assert (sg.neighbors[:, 0] == np.arange(m)).all() and sg.neighbor_mask[:, 0].all()
        counts = sg.neighbor_mask.sum(1)
        assert (sg.neighbor_mask == (np.arange(sg.width)[None, :] < counts[:, None])).all()
        assert (sg.neighbors[~sg.neighbor_mask] == 0).all()
        for i in range(m):
            row = sg.neighbors[i, : counts[i]]
            assert len(set(row.tolist())) == len(row), f"{where}: duplicate neighbour in row {i}"
            d2 = ((sg.coords[row] - sg.coords[i]) ** 2).sum(1)
            assert (np.diff(d2) >= 0).all(), f"{where}: row {i} not in distance order"
            for j in row[1:]:
                assert segment_clear(belief, *sg.coords[i], *sg.coords[j]), f"{where}: edge {i}->{j} blocked"


def test_rows_are_clear_k_nearest_plus_chain_edges(states, sparse):
    """Each row holds exactly the clear ones of its k nearest (brute force, ties by key); any
    further entry is a chain / fallback edge, shorter than the radius (checked clear above)."""
    widths = {}
    for where, g, belief, _, _, sg in _each(states, sparse):
        keys = g.keys[sg.nodes]
        for i in range(len(sg)):
            d2 = ((sg.coords - sg.coords[i]) ** 2).sum(1)
            nearest = np.lexsort((keys, d2))[:K_SPARSE]
            clear = {int(j) for j in nearest if segment_clear(belief, *sg.coords[i], *sg.coords[j])}
            row = set(sg.neighbors[i, : sg.neighbor_mask[i].sum()].tolist())
            assert row & set(nearest.tolist()) == clear, f"{where}: row {i}"
            for j in row - clear:
                assert d2[j] < RADIUS**2, f"{where}: extra edge {i}->{j} is no chain edge"
        widths[where] = sg.width
    print("\nneighbour widths:", sorted(set(widths.values())))


def test_much_smaller_on_large_map(states, sparse):
    ratios = []
    for name, g, *_ in states:
        if not name.startswith("large") or g.n < 1000:
            continue
        full, centres_only = len(sparse[(name, True, "all")]), len(sparse[(name, False, "all")])
        ratios.append((name, g.n, full, centres_only))
        assert full <= 0.35 * g.n, f"{name}: {full} sparse nodes of {g.n}"
        assert centres_only <= 0.1 * g.n, f"{name}: {centres_only} sparse nodes of {g.n}"
    assert len(ratios) >= 3
    print("\nrarefaction sizes (state, dense, sparse, sparse without covered):")
    for name, n, full, co in ratios:
        print(f"  {name}: {n} -> {full} ({full / n:.1%}), {co} ({co / n:.1%})")


def test_dense_path_to(states, sparse):
    for where, g, _, cur, _, sg in _each(states, sparse):
        for i in range(len(sg)):
            path = sg.dense_path_to(i)
            assert path[0] == cur and path[-1] == sg.nodes[i]
            for a, b in zip(path[:-1].tolist(), path[1:].tolist(), strict=True):
                assert g.is_neighbour(a, b), f"{where}: {a}->{b} on the path to {i} is no dense edge"
        assert sg.index_of(cur) == sg.current


def test_deterministic(states, sparse):
    for name, g, belief, cur, _ in states:
        a = sparse[(name, True, "all")]
        b = rarefy(copy.deepcopy(g), belief.copy(), cur, RADIUS, K_SPARSE, paths=g.shortest_paths(cur))
        for field in ("nodes", "coords", "neighbors", "neighbor_mask", "centres"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=f"{name}: {field}")
        assert a.current == b.current


def test_edge_variants_share_nodes(states, sparse):
    """``chain_edges`` changes edges only; "needed" adds few edges beyond the k-NN ones."""
    for name, *_ in states:
        for kc in (True, False):
            a, b = sparse[(name, kc, "all")], sparse[(name, kc, "needed")]
            np.testing.assert_array_equal(a.nodes, b.nodes)
            assert a.current == b.current
            assert b.neighbor_mask.sum() <= a.neighbor_mask.sum() + len(b), name


def test_observation_matches_dense_and_runs_policy(states, sparse):
    torch.manual_seed(0)
    net = PolicyNet(n_layers=1, embed_dim=16, n_heads=2, ff_dim=32).eval()
    for where, g, _, _, dense_obs, sg in _each(states, sparse):
        obs = sg.observation(g)
        assert set(obs) == set(dense_obs)
        np.testing.assert_array_equal(obs["node_features"], dense_obs["node_features"][sg.nodes])
        assert obs["node_features"].dtype == np.float32 and obs["node_mask"].all()
        assert int(obs["current"]) == sg.current
        with torch.no_grad():
            logits = net(to_tensors(obs))[0].numpy()
        valid = obs["neighbor_mask"][sg.current]
        assert logits.shape == (sg.width,)
        assert np.isfinite(logits[valid]).all() and np.isneginf(logits[~valid]).all(), where


# --------------------------------------------------------------------------- Alg. 1 on a crafted map
def corridor_graph() -> tuple[InformativeGraph, np.ndarray]:
    """An L-shaped corridor (horizontal arm y 8..23, vertical arm x 176..199), fully known."""
    belief = np.full((210, 210), OCCUPIED, dtype=np.uint8)
    belief[8:24, 8:200] = FREE
    belief[8:200, 176:200] = FREE
    g = InformativeGraph(belief.shape, (12, 12), LARGE)
    g.rebuild_all(belief, FrontierMap(belief, 4))
    g.utility[:] = 0
    return g, belief


def _set_single_target(g: InformativeGraph, xy: tuple[int, int]) -> int:
    t = int(g.index_of_key[g.key_of(*xy)])
    assert t >= 0
    g.utility[t] = 10
    return t


def test_straight_line_of_sight_keeps_only_ends():
    g, belief = corridor_graph()
    t = _set_single_target(g, (164, 12))
    sg = rarefy(g, belief, 0, radius=10_000, k_sparse=K_SPARSE)
    assert sorted(sg.nodes.tolist()) == sorted([0, t])
    assert len(sg.dense_path_to(sg.index_of(t))) >= 10  # many dense nodes, two sparse ones


def test_break_points_follow_alg1_around_a_corner():
    g, belief = corridor_graph()
    t = _set_single_target(g, (188, 196))
    for radius in (40.0, 10_000.0):
        sg = rarefy(g, belief, 0, radius=radius, k_sparse=K_SPARSE)
        path = sg.dense_path_to(sg.index_of(t)).tolist()
        on_path = [v for v in path if v in set(sg.nodes.tolist())]
        assert sorted(on_path) == sorted(sg.nodes.tolist()), "every kept node lies on the one path"
        assert on_path[0] == 0 and on_path[-1] == t and len(on_path) >= 3  # the corner breaks sight
        c = g.coords
        for a, b in zip(on_path[:-1], on_path[1:], strict=True):
            # Chain segment: clear and shorter than the radius, and it is a sparse edge.
            assert segment_clear(belief, *c[a], *c[b]) and np.hypot(*(c[b] - c[a])) < radius
            assert sg.index_of(b) in sg.neighbors[sg.index_of(a)][sg.neighbor_mask[sg.index_of(a)]]
        for a, b in zip(on_path[:-2], on_path[1:-1], strict=True):
            # Greedy: b was kept because the segment from a to the node after b fails.
            nxt = c[path[path.index(b) + 1]]
            assert not (segment_clear(belief, *c[a], *nxt) and np.hypot(*(nxt - c[a])) < radius)
        if radius < 1000:
            # Every segment is shorter than the radius, so there are more than length / radius.
            length = sum(np.hypot(*(c[b] - c[a])) for a, b in zip(on_path[:-1], on_path[1:], strict=True))
            assert len(on_path) - 1 > length / radius and len(on_path) > 5


def test_no_utility_gives_robot_only():
    g, belief = corridor_graph()
    sg = rarefy(g, belief, 0, radius=RADIUS, k_sparse=K_SPARSE)
    assert isinstance(sg, SparseGraph) and sg.nodes.tolist() == [0] and sg.current == 0
    assert sg.neighbor_mask.sum() == 1 and sg.edges().shape == (0, 2)
    obs = sg.observation(g)
    assert obs["node_features"].shape == (1, len(NODE_FEATURES))
    assert obs["node_features"][0, 4] == 0  # its own path length


def test_bad_arguments():
    g, belief = corridor_graph()
    with pytest.raises(ValueError):
        rarefy(g, belief, 0, radius=0, k_sparse=K_SPARSE)
    with pytest.raises(ValueError):
        rarefy(g, belief, 0, radius=RADIUS, k_sparse=0)
    with pytest.raises(ValueError):
        rarefy(g, belief, 0, radius=RADIUS, k_sparse=K_SPARSE, chain_edges="some")


def test_sparse_teacher_label_is_the_neighbour_furthest_along_the_way():
    from deepexplore.rl.workers import sparse_teacher_slot
    g, belief = corridor_graph()
    t = _set_single_target(g, (188, 196))
    sg = rarefy(g, belief, 0, radius=40.0, k_sparse=K_SPARSE)
    slot = sparse_teacher_slot(g, sg, goal=t, tolerance=0.0)
    cur = sg.current
    chosen = int(sg.nodes[sg.neighbors[cur, slot]])
    on_path = set(sg.dense_path_to(sg.index_of(t)).tolist())
    nbrs = [int(sg.nodes[j]) for j, ok in zip(sg.neighbors[cur], sg.neighbor_mask[cur], strict=True) if ok and j != cur]
    assert chosen in on_path  # no detour in a corridor
    # Of the neighbours on the way, the one that leaves the least still to drive.
    left = {v: sg.dense_dist[t] - sg.dense_dist[v] for v in nbrs if v in on_path}
    assert left[chosen] == min(left.values()) and len(left) >= 2
    # At the goal there is nothing left to approach: no label.
    at_goal = rarefy(g, belief, t, radius=40.0, k_sparse=K_SPARSE)
    assert sparse_teacher_slot(g, at_goal, goal=t, tolerance=0.0) is None
