"""Policy / critic networks: sparse attention, masking, batching, precision."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from _reference import outputs_and_gradients
from deepexplore.graph.observation import CRITIC_KEYS, to_tensors, trim
from deepexplore.policy.attention import (
    NeighbourAttention,
    NeighbourIndex,
    dense_masked_attention,
    neighbour_attention,
)
from deepexplore.policy.batch import belief_critic_observation, collate, random_observation
from deepexplore.policy.network import NetConfig, PolicyNet, QNet, pack_real_nodes, widen_input

pytestmark = [pytest.mark.filterwarnings("ignore:Sparse CSR tensor support is in beta"),
              pytest.mark.usefixtures("one_thread")]  # tests/conftest.py


SMALL = NetConfig(embed_dim=32, n_heads=4, n_layers=2, ff_dim=64)


def _random_graph(gen: torch.Generator, b: int, n: int, k: int, p_drop: float = 0.3):
    """(neighbors, neighbor_mask) with unique neighbours per row and some padded rows."""
    nb = torch.stack([torch.stack([torch.randperm(n, generator=gen)[:k] for _ in range(n)]) for _ in range(b)])
    mask = torch.rand(b, n, k, generator=gen) > p_drop
    mask[0, -2:] = False  # two padded nodes without any neighbour
    nb = torch.where(mask, nb, torch.zeros_like(nb))
    return nb, mask


def _adjacency(nb: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    b, n, k = nb.shape
    adj = torch.zeros(b, n, n, dtype=torch.bool)
    bi = torch.arange(b).view(b, 1, 1).expand(b, n, k)
    ni = torch.arange(n).view(1, n, 1).expand(b, n, k)
    adj[bi[mask], ni[mask], nb[mask]] = True
    return adj


def _heads(t: torch.Tensor, b: int, n: int, h: int) -> torch.Tensor:
    """(B*N*H, dh) node-major -> (B, H, N, dh)."""
    return t.view(b, n, h, -1).permute(0, 2, 1, 3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sparse_attention_equals_dense_forward_and_backward(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    b, n, k, h, dh = 3, 17, 6, 2, 4
    nb, mask = _random_graph(gen, b, n, k)
    index = NeighbourIndex(nb, mask, h)
    q, kk, v = (torch.randn(b * n * h, dh, generator=gen, dtype=torch.float64, requires_grad=True) for _ in range(3))
    out = neighbour_attention(q, kk, v, index)
    ref = dense_masked_attention(_heads(q, b, n, h), _heads(kk, b, n, h), _heads(v, b, n, h),
                                 _adjacency(nb, mask).unsqueeze(1))
    ref = ref.permute(0, 2, 1, 3).reshape(b * n * h, dh)
    torch.testing.assert_close(out, ref)
    g = torch.randn(out.shape, generator=gen, dtype=torch.float64)
    grads = torch.autograd.grad(out, (q, kk, v), g)
    grads_ref = torch.autograd.grad(ref, (q, kk, v), g)
    for a, r in zip(grads, grads_ref, strict=True):
        torch.testing.assert_close(a, r)


def test_sparse_attention_gradcheck() -> None:
    gen = torch.Generator().manual_seed(3)
    b, n, k, h, dh = 2, 6, 3, 2, 3
    nb, mask = _random_graph(gen, b, n, k)
    index = NeighbourIndex(nb, mask, h)
    args = tuple(torch.randn(b * n * h, dh, generator=gen, dtype=torch.float64, requires_grad=True) for _ in range(3))
    assert torch.autograd.gradcheck(lambda q, kk, v: neighbour_attention(q, kk, v, index), args)


def test_neighbour_attention_module_equals_dense() -> None:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(4)
    b, n, k, d, h = 2, 30, 8, 32, 4
    nb, mask = _random_graph(gen, b, n, k)
    att = NeighbourAttention(d, h)
    x = torch.randn(b, n, d, generator=gen)
    out = att(x, NeighbourIndex(nb, mask, h))
    q = att.q(x).view(b, n, h, -1).transpose(1, 2)
    kk = att.k(x).view(b, n, h, -1).transpose(1, 2)
    v = att.v(x).view(b, n, h, -1).transpose(1, 2)
    o = dense_masked_attention(q, kk, v, _adjacency(nb, mask).unsqueeze(1)).transpose(1, 2).reshape(b, n, d)
    torch.testing.assert_close(out, att.out(o), atol=1e-5, rtol=1e-5)


def test_dense_reference_rows_without_neighbours_attend_to_themselves() -> None:
    q = torch.randn(1, 3, 4)
    v = torch.randn(1, 3, 4)
    mask = torch.zeros(1, 3, 3, dtype=torch.bool)
    mask[0, 0, 1] = True
    out = dense_masked_attention(q, q, v, mask)
    torch.testing.assert_close(out[0, 0], v[0, 1])
    torch.testing.assert_close(out[0, 1:], v[0, 1:])


def _obs_batch(sizes, k=8, n_max=None, critic=False, seed=0):
    rng = np.random.default_rng(seed)
    return [random_observation(rng, n, k, n_max=n_max, critic=critic) for n in sizes]


def test_collate_pads_to_largest_real_graph() -> None:
    obs = _obs_batch([5, 12, 9], n_max=40, critic=True)
    batch = collate(obs)
    assert set(batch) == set(CRITIC_KEYS)
    assert batch["node_features"].shape == (3, 12, 4)
    assert batch["neighbors"].shape == (3, 12, 8) and batch["neighbors"].dtype == torch.int64
    assert batch["node_mask"].sum(dim=1).tolist() == [5, 12, 9]
    assert not batch["neighbor_mask"][0, 5:].any()
    assert (batch["node_features"][0, 5:] == 0).all()
    assert batch["current"].shape == (3,) and batch["action_nodes"].shape == (3, 8)
    for i, o in enumerate(obs):
        n = int(o["node_mask"].sum())
        np.testing.assert_array_equal(batch["neighbors"][i, :n].numpy(), o["neighbors"][:n])
    single = to_tensors(obs[1])
    for key, value in single.items():
        torch.testing.assert_close(value[0], batch[key][1])


@pytest.mark.parametrize("net_cls", [PolicyNet, QNet])
def test_outputs_independent_of_padding_and_batch(net_cls) -> None:
    torch.manual_seed(1)
    net = net_cls(SMALL).eval()
    obs = _obs_batch([7, 25, 16], critic=True, seed=1)
    padded = [random_observation(np.random.default_rng(1), 7, 8, n_max=60, critic=True)]
    with torch.no_grad():
        together = net(collate(obs))
        for i, o in enumerate(obs):
            alone = net(to_tensors(o))
            torch.testing.assert_close(alone[0], together[i], atol=1e-5, rtol=1e-5)
        # The same graph padded by the env to N_max (untrimmed) gives the same output.
        untrimmed = {k: torch.from_numpy(np.asarray(v)).unsqueeze(0) for k, v in padded[0].items()}
        torch.testing.assert_close(net(untrimmed)[0], together[0], atol=1e-5, rtol=1e-5)


def test_policy_gives_zero_probability_to_non_neighbours_and_padding() -> None:
    torch.manual_seed(2)
    net = PolicyNet(SMALL)
    obs = _obs_batch([6, 30, 14], k=10, seed=2)
    for o in obs:
        cur = int(o["current"])
        o["neighbor_mask"][cur, 3:6] = False  # some blocked slots
        o["neighbors"][cur, 3:6] = 0
    batch = collate(obs)
    logits = net(batch)
    probs = torch.softmax(logits, dim=-1)
    ar = torch.arange(3)
    valid = batch["neighbor_mask"][ar, batch["current"]]
    assert (probs[~valid] == 0).all()
    assert torch.isneginf(logits[~valid]).all()
    torch.testing.assert_close(probs.sum(-1), torch.ones(3))
    # Slots map to real nodes only; a node outside the neighbour list never gets mass.
    nodes = batch["neighbors"][ar, batch["current"]]
    for i in range(3):
        per_node = torch.zeros(batch["node_mask"].shape[1]).index_add_(0, nodes[i], probs[i].detach())
        allowed = torch.zeros_like(per_node, dtype=torch.bool)
        allowed[nodes[i][valid[i]]] = True
        assert (per_node[~allowed] == 0).all()
        assert not allowed[~batch["node_mask"][i]].any()


def test_padded_node_features_do_not_matter() -> None:
    torch.manual_seed(3)
    net = PolicyNet(SMALL).eval()
    (o,) = _obs_batch([10], n_max=20, seed=3)
    a = {k: torch.from_numpy(np.asarray(v)).unsqueeze(0) for k, v in o.items()}
    b = {k: v.clone() for k, v in a.items()}
    b["node_features"][0, 10:] = torch.randn(10, 4) * 100
    with torch.no_grad():
        torch.testing.assert_close(net(a), net(b))


def test_act_greedy_and_sampling() -> None:
    torch.manual_seed(4)
    net = PolicyNet(SMALL)
    (o,) = _obs_batch([20], seed=4)
    cur = int(o["current"])
    o["neighbor_mask"][cur, 1:4] = False
    with torch.no_grad():
        logits = net(to_tensors(o))[0]
    assert net.act(o, greedy=True) == int(torch.argmax(logits))
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    s1 = [net.act(o, greedy=False, generator=g1) for _ in range(50)]
    s2 = [net.act(o, greedy=False, generator=g2) for _ in range(50)]
    assert s1 == s2
    rng = np.random.default_rng(0)
    s3 = [net.act(o, greedy=False, generator=rng) for _ in range(50)]
    valid = set(np.flatnonzero(o["neighbor_mask"][cur]).tolist())
    assert set(s1) <= valid and set(s3) <= valid


def test_belief_critic_observation() -> None:
    (o,) = _obs_batch([12], seed=5)
    c = belief_critic_observation(o)
    cur = int(o["current"])
    np.testing.assert_array_equal(c["action_nodes"], o["neighbors"][cur])
    np.testing.assert_array_equal(c["action_mask"], o["neighbor_mask"][cur])
    assert c["node_features"] is o["node_features"]
    assert c["action_nodes"].dtype == np.int64
    torch.manual_seed(5)
    q = QNet(SMALL)(to_tensors(c))
    assert q.shape == (1, 8)
    assert (q[0][~torch.from_numpy(c["action_mask"])] == 0).all()


def test_trim_keeps_real_nodes() -> None:
    (o,) = _obs_batch([9], n_max=30, seed=6)
    t = trim(o)
    assert t["node_features"].shape == (9, 4) and t["neighbors"].shape == (9, 8)
    assert t["current"] == o["current"]


def test_bf16_precision_is_close_to_fp32_and_weights_stay_fp32() -> None:
    torch.manual_seed(6)
    net = PolicyNet(SMALL).eval()
    batch = collate(_obs_batch([15, 22], seed=6))
    with torch.no_grad():
        ref = torch.softmax(net(batch), -1)
        net.set_precision("bf16")
        assert net.precision == "bf16"
        low = torch.softmax(net(batch), -1)
        net.set_precision("fp32")
        again = torch.softmax(net(batch), -1)
    assert all(p.dtype == torch.float32 for p in net.parameters())
    torch.testing.assert_close(low, ref, atol=3e-2, rtol=0)
    torch.testing.assert_close(again, ref)
    net.set_precision("bf16")
    loss = torch.nan_to_num(net(batch), neginf=0.0).sum()
    loss.backward()
    assert all(p.grad is None or (p.grad.dtype == torch.float32 and torch.isfinite(p.grad).all())
               for p in net.parameters())


def test_full_size_network_shapes() -> None:
    torch.manual_seed(7)
    net = PolicyNet()
    assert net.cfg.embed_dim == 128 and net.cfg.n_layers == 6 and net.cfg.n_heads == 8
    assert len(net.encoder.layers) == 6 and net.encoder.layers[0].ff.fc1.out_features == 512
    batch = collate(_obs_batch([40, 33], k=20, seed=7))
    with torch.no_grad():
        logits = net(batch)
    assert logits.shape == (2, 20)
    assert torch.isfinite(logits[batch["neighbor_mask"][torch.arange(2), batch["current"]]]).all()
    assert (logits.abs()[torch.isfinite(logits)] <= 10.0 + 1e-6).all()  # tanh clipping C = 10


def test_index_transpose_is_the_transposed_pattern() -> None:
    gen = torch.Generator().manual_seed(8)
    nb, mask = _random_graph(gen, 2, 9, 4)
    index = NeighbourIndex(nb, mask, 3)
    values = torch.randn(index.col.numel(), dtype=torch.float64, generator=gen)
    dense = index.csr(values).to_dense()
    torch.testing.assert_close(index.csr_t(values).to_dense(), dense.t())
    assert math.isclose(float(dense.sum()), float(values.sum()))


# --------------------------------------------------------------------------- inference fast path
def _both_paths(net, batch, index=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(reference output, fast-path output) of ``net`` on ``batch`` without autograd."""
    with torch.inference_mode():
        net.fast_inference = False
        ref = net(batch, index)
        net.fast_inference = True
        assert net.inference_trunk() is not None
        fast = net(batch, index)
    return ref, fast


def _assert_same_logits(ref: torch.Tensor, fast: torch.Tensor, atol: float) -> None:
    assert torch.equal(torch.isfinite(ref), torch.isfinite(fast))  # same -inf (masked) slots
    finite = torch.isfinite(ref)
    torch.testing.assert_close(fast[finite], ref[finite], atol=atol, rtol=0)


@pytest.mark.parametrize("net_cls", [PolicyNet, QNet])
@pytest.mark.parametrize("cfg", [SMALL, NetConfig()], ids=["small", "paper"])
def test_fast_path_equals_reference_on_padded_batches(net_cls, cfg) -> None:
    torch.manual_seed(10)
    net = net_cls(cfg).eval()
    sizes = [7, 40, 23, 3]
    obs = _obs_batch(sizes, k=12, n_max=50, critic=True, seed=10)
    obs[2]["neighbor_mask"][3] = False  # a real node without any neighbour (attends to itself)
    # B > 1 padded to the largest graph, B = 1 trimmed, and B = 1 untrimmed (env padding).
    batches = [collate(obs)] + [to_tensors(o) for o in obs]
    batches.append({k: torch.from_numpy(np.asarray(v)).unsqueeze(0) for k, v in obs[0].items()})
    for batch in batches:
        ref, fast = _both_paths(net, batch)
        _assert_same_logits(ref, fast, atol=1e-5)
    # A shared precomputed index (as the SAC learner passes to the twin critics).
    batch = collate(obs)
    _assert_same_logits(*_both_paths(net, batch, NeighbourIndex.from_obs(batch, cfg.n_heads)), atol=1e-5)


def test_shipped_model_fast_path_on_simulator_observations() -> None:
    from deepexplore.maps import generate_dungeon
    from deepexplore.planners import NearestFrontierPlanner
    from deepexplore.planners.drl import load_policy
    from deepexplore.sim import Explorer

    net, _ = load_policy()  # the shipped checkpoint, unchanged
    sim = Explorer(generate_dungeon(3))
    planner = NearestFrontierPlanner()
    planner.reset(sim)
    checked = []
    while not sim.done and sim.graph.n < 200:
        obs = sim.observation()
        if sim.steps % 8 == 0:
            ref, fast = _both_paths(net, to_tensors(obs))
            _assert_same_logits(ref, fast, atol=1e-4)
            checked.append(sim.graph.n)
        target = planner.plan(sim)
        if target is None:
            break
        sim.move_to(target)
    assert len(checked) >= 3 and max(checked) >= 100


def test_fast_path_only_without_autograd_and_follows_weight_updates() -> None:
    torch.manual_seed(11)
    net = PolicyNet(SMALL)
    batch = collate(_obs_batch([9, 14], seed=11))
    assert net.inference_trunk() is None  # autograd on: the differentiable modules' path
    logits = net(batch)
    assert logits.requires_grad
    with torch.no_grad():
        first = net.inference_trunk()
        assert first is not None and net.inference_trunk() is first  # cached
        before = net(batch)
    # An optimiser step changes the weights in place: the packed copy must follow.
    opt = torch.optim.SGD(net.parameters(), lr=0.01)
    torch.nan_to_num(logits, neginf=0.0).square().sum().backward()
    opt.step()
    ref, fast = _both_paths(net, batch)
    _assert_same_logits(ref, fast, atol=1e-5)
    assert float(torch.nan_to_num(fast - before).abs().max()) > 1e-2  # the step did change them
    with torch.no_grad():
        assert net.inference_trunk() is not first
    # So must load_state_dict and a copy of the module.
    other = PolicyNet(SMALL)
    other.load_state_dict(net.state_dict())
    _assert_same_logits(_both_paths(net, batch)[1], _both_paths(other, batch)[1], atol=1e-6)
    import copy

    clone = copy.deepcopy(net)
    assert clone._inference is None
    _assert_same_logits(_both_paths(clone, batch)[1], ref, atol=1e-5)
    # bf16 keeps its mixed-precision layers.
    net.set_precision("bf16")
    with torch.no_grad():
        assert net.inference_trunk() is None


@pytest.mark.parametrize("net_cls", [PolicyNet, QNet])
@pytest.mark.parametrize("n", [1, 2])
def test_one_and_two_node_graphs(net_cls, n) -> None:
    """Graphs with N*H < K (a start in a closet) used to crash the sparse kernels."""
    torch.manual_seed(3)
    net = net_cls(NetConfig()).eval()  # paper sizes: H = 8, K = 20
    obs = random_observation(np.random.default_rng(n), n, 20, critic=True)
    untrimmed = random_observation(np.random.default_rng(n), n, 20, n_max=12, critic=True)
    ref, fast = _both_paths(net, to_tensors(obs))
    _assert_same_logits(ref, fast, atol=1e-4)
    valid = torch.from_numpy(obs["action_mask"] if net_cls is QNet else obs["neighbor_mask"][int(obs["current"])])
    assert valid.any() and torch.isfinite(ref[0][valid]).all()
    # Padding it further by hand changes nothing for the real nodes.
    big = {k: torch.from_numpy(np.asarray(v)).unsqueeze(0) for k, v in untrimmed.items()}
    with torch.inference_mode():
        _assert_same_logits(ref, net(big), atol=1e-5)


@pytest.mark.parametrize("fast", [True, False])
def test_network_reads_its_input_dim_features_and_widening_keeps_outputs(fast) -> None:
    torch.manual_seed(5)
    net4 = PolicyNet(SMALL).eval()
    obs = to_tensors(random_observation(np.random.default_rng(5), 30, 8))  # the paper's 4 features
    extra = dict(obs)
    extra["node_features"] = torch.cat([obs["node_features"], torch.rand(1, 30, 1)], dim=-1)
    net5 = PolicyNet(SMALL.with_(input_dim=5)).eval()
    net5.load_state_dict(widen_input(net4.state_dict(), 5))
    net4.fast_inference = net5.fast_inference = fast
    with torch.no_grad():
        base = net4(obs)
        torch.testing.assert_close(net4(extra), base)  # a 4-feature model ignores the 5th column
        torch.testing.assert_close(net5(extra), base)  # the widened model starts where it was
        net5.encoder.embed.weight.data[:, 4] = 1.0  # ... and does read the new feature
        net5.drop_inference_cache()
        assert not torch.allclose(net5(extra), base)
        with pytest.raises(ValueError, match="reads 5 node features but the observation has 4"):
            net5(obs)
    with pytest.raises(ValueError, match="cannot narrow"):
        widen_input(net5.state_dict(), 4)


def test_collate_refuses_mixed_feature_widths() -> None:
    rng = np.random.default_rng(3)
    a, b = random_observation(rng, 6, 4), random_observation(rng, 6, 4)
    b["node_features"] = np.concatenate([b["node_features"], np.zeros((6, 1), np.float32)], axis=1)
    with pytest.raises(ValueError, match="cannot batch node_features of shape \\(N, 5\\) with \\(N, 4\\)"):
        collate([a, b])


def test_the_compact_model_ships_by_name_and_explores():
    from deepexplore.maps import generate_dungeon
    from deepexplore.planners import make_planner
    from deepexplore.policy.checkpoint import load_policy
    from deepexplore.sim import Explorer
    from deepexplore.sim.episode import run_discrete_episode

    net, meta = load_policy("compact")
    assert sum(p.numel() for p in net.parameters()) < 300_000  # 3 layers, d = 64
    result = run_discrete_episode(Explorer(generate_dungeon(3)), make_planner("drl:checkpoint=compact"))
    assert result.success


def test_pack_real_nodes_renumbers_the_neighbours_into_one_graph() -> None:
    # graph 0: nodes 0, 1 real (of 3); graph 1: nodes 0, 1, 2 real
    obs = {
        "node_features": torch.arange(6, dtype=torch.float32).view(2, 3, 1),
        "node_mask": torch.tensor([[True, True, False], [True, True, True]]),
        "neighbors": torch.tensor([[[0, 1], [1, 0], [0, 0]], [[0, 2], [1, 2], [2, 0]]]),
        "neighbor_mask": torch.tensor([[[True, True], [True, False], [False, False]],
                                       [[True, True], [True, True], [True, True]]]),
    }
    packed, rows = pack_real_nodes(obs)
    assert rows.tolist() == [0, 1, 3, 4, 5]
    assert packed["node_features"].view(-1).tolist() == [0.0, 1.0, 3.0, 4.0, 5.0]
    assert packed["neighbors"][0].tolist() == [[0, 1], [1, 0], [2, 4], [3, 4], [4, 2]]
    assert packed["neighbor_mask"][0].tolist() == [[True, True], [True, False], [True, True], [True, True],
                                                   [True, True]]
    assert pack_real_nodes({**obs, "node_mask": torch.ones(2, 3, dtype=torch.bool)}) is None  # nothing padded
    assert pack_real_nodes({k: v[:1] for k, v in obs.items()}) is None  # one graph


@pytest.mark.parametrize("net_cls", [PolicyNet, QNet])
def test_packed_batches_give_the_padded_batches_outputs_and_gradients(net_cls) -> None:
    """Training's forward and backward pass on the real nodes only equal those on every padded row."""
    torch.manual_seed(5)
    net = net_cls(NetConfig(embed_dim=32, n_heads=4, n_layers=2, ff_dim=64))
    rng = np.random.default_rng(5)
    batch = collate([random_observation(rng, n, 20, critic=True) for n in (40, 7, 90, 2, 63)])
    results = []
    for pack in (True, False):
        net.pack_batches = pack
        results.append(outputs_and_gradients(net, batch))
    (packed, packed_grads), (padded, padded_grads) = results
    assert torch.equal(torch.isfinite(packed), torch.isfinite(padded))
    finite = torch.isfinite(padded)
    torch.testing.assert_close(packed[finite], padded[finite], atol=1e-5, rtol=1e-5)
    for a, b in zip(packed_grads, padded_grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    with torch.no_grad():  # and the inference path, compiled kernels or not
        for pack in (True, False):
            net.pack_batches = pack
            results.append(net(batch))
    torch.testing.assert_close(results[2][finite], padded[finite], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(results[3][finite], padded[finite], atol=1e-4, rtol=1e-4)
