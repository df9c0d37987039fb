"""The compiled CPU kernels of the inference path (deepexplore.policy.native): equal to torch's
sparse kernels and to the dense reference, on every head layout they accept, and a clear
fallback where they cannot be built."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from _reference import outputs_and_gradients
from deepexplore.graph.observation import to_tensors
from deepexplore.policy import native
from deepexplore.policy.attention import NeighbourIndex, NeighbourList, dense_masked_attention, neighbour_attention
from deepexplore.policy.batch import collate, random_observation
from deepexplore.policy.network import NetConfig, PolicyNet, QNet

pytestmark = [pytest.mark.filterwarnings("ignore:Sparse CSR tensor support is in beta"),
              pytest.mark.usefixtures("one_thread")]  # tests/conftest.py

needs_kernels = pytest.mark.skipif(not native.available(),
                                   reason=f"compiled kernels unavailable: {native.unavailable_reason()}")


def _graph(gen: torch.Generator, n: int, k: int, duplicates: bool = False):
    """(neighbors (n, k) int64, mask (n, k) bool): random slots, some padded, two empty rows."""
    if duplicates:
        nb = torch.randint(0, n, (n, k), generator=gen)
    else:
        nb = torch.stack([torch.randperm(n, generator=gen)[:k] for _ in range(n)])
    mask = torch.rand(n, k, generator=gen) > 0.25
    mask[3] = False
    mask[-1] = False
    return torch.where(mask, nb, torch.zeros_like(nb)), mask


@needs_kernels
@pytest.mark.parametrize("heads, head_dim", [(4, 16), (8, 16), (3, 16), (2, 32), (1, 64), (16, 16)])
@pytest.mark.parametrize("duplicates", [False, True])
def test_attention_equals_torch_kernels_and_dense_reference(heads: int, head_dim: int, duplicates: bool) -> None:
    gen = torch.Generator().manual_seed(heads * 100 + head_dim + duplicates)
    n, k = 70, 20
    d = heads * head_dim
    nb, mask = _graph(gen, n, k, duplicates)
    q, kk, v = (torch.randn(n, d, generator=gen) * 2 for _ in range(3))
    out = native.neighbour_attention(q, kk, v, nb.to(torch.int32), mask, heads, 1.0 / head_dim ** 0.5)
    index = NeighbourIndex(nb.unsqueeze(0), mask.unsqueeze(0), heads)
    ref = neighbour_attention(q.view(-1, head_dim), kk.view(-1, head_dim), v.view(-1, head_dim), index)
    torch.testing.assert_close(out, ref.view(n, d), atol=1e-5, rtol=1e-4)
    if not duplicates:  # the dense mask cannot count a neighbour twice
        adj = torch.zeros(n, n, dtype=torch.bool)
        rows = torch.arange(n).view(n, 1).expand(n, k)
        adj[rows[mask], nb[mask]] = True

        def per_head(t):
            return t.view(n, heads, head_dim).transpose(0, 1)

        dense = dense_masked_attention(per_head(q), per_head(kk), per_head(v), adj.unsqueeze(0))
        torch.testing.assert_close(out, dense.transpose(0, 1).reshape(n, d), atol=1e-5, rtol=1e-4)
    # rows without a real neighbour attend to themselves
    torch.testing.assert_close(out[3], v[3])
    torch.testing.assert_close(out[-1], v[-1])


@needs_kernels
@pytest.mark.parametrize("heads, head_dim", [(4, 16), (8, 16), (3, 16), (2, 32), (1, 64)])
@pytest.mark.parametrize("duplicates", [False, True])
def test_attention_backward_equals_torch_kernels(heads: int, head_dim: int, duplicates: bool) -> None:
    """Gradients of q, k and v through the compiled kernels (training's path) against autograd
    through torch's sparse kernels, with duplicate neighbours and rows without any."""
    gen = torch.Generator().manual_seed(heads * 10 + head_dim + duplicates)
    n, k = 70, 20
    d = heads * head_dim
    nb, mask = _graph(gen, n, k, duplicates)
    q, kk, v = (torch.randn(n, d, generator=gen).requires_grad_() for _ in range(3))
    grad_out = torch.randn(n, d, generator=gen)
    index = NeighbourIndex(nb.unsqueeze(0), mask.unsqueeze(0), heads)
    ref = neighbour_attention(q.view(-1, head_dim), kk.view(-1, head_dim), v.view(-1, head_dim), index)
    expect = torch.autograd.grad(ref.view(n, d), (q, kk, v), grad_out)
    got = native.neighbour_attention_backward(q.detach(), kk.detach(), v.detach(), nb.to(torch.int32), mask, heads,
                                              1.0 / head_dim ** 0.5, grad_out)
    for name, a, b in zip("qkv", got, expect, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4, msg=lambda m, name=name: f"grad {name}: {m}")


@needs_kernels
def test_attention_backward_refuses_mismatched_arguments() -> None:
    nb, mask = torch.zeros(4, 2, dtype=torch.int32), torch.ones(4, 2, dtype=torch.bool)
    x = torch.zeros(4, 16)
    with pytest.raises(ValueError, match="grad_out must be \\(4, 16\\)"):
        native.neighbour_attention_backward(x, x, x, nb, mask, 1, 0.25, torch.zeros(4, 8))
    with pytest.raises(ValueError, match="int32 and bool"):
        native.neighbour_attention_backward(x, x, x, nb.long(), mask, 1, 0.25, x)


@needs_kernels
@pytest.mark.parametrize("net_cls", [PolicyNet, QNet])
def test_training_path_gradients_equal_with_both_kernels(net_cls) -> None:
    """A training step's forward and backward through the compiled attention equal torch's."""
    torch.manual_seed(6)
    net = net_cls(NetConfig(embed_dim=64, n_heads=4, n_layers=2, ff_dim=128))
    rng = np.random.default_rng(6)
    batch = collate([random_observation(rng, n, 20, critic=True) for n in (50, 3, 120, 1)])
    assert net._compiled_training(batch)
    results = []
    for compiled in (True, False):
        net.compiled_kernels = compiled
        results.append(outputs_and_gradients(net, batch))
    (a, grads_a), (b, grads_b) = results
    finite = torch.isfinite(b)
    assert torch.equal(torch.isfinite(a), finite)
    torch.testing.assert_close(a[finite], b[finite], atol=1e-5, rtol=1e-4)
    for ga, gb in zip(grads_a, grads_b, strict=True):
        torch.testing.assert_close(ga, gb, atol=1e-4, rtol=1e-4)


@needs_kernels
def test_attention_reads_column_blocks_of_a_fused_projection_and_writes_into_out() -> None:
    gen = torch.Generator().manual_seed(5)
    n, k, heads, dh = 50, 12, 4, 16
    d = heads * dh
    nb, mask = _graph(gen, n, k)
    qkv = torch.randn(n, 3 * d, generator=gen)
    q, kk, v = qkv[:, :d], qkv[:, d:2 * d], qkv[:, 2 * d:]
    wide = torch.full((n, d + 16), 7.0)
    out = native.neighbour_attention(q, kk, v, nb.to(torch.int32), mask, heads, 0.25, out=wide[:, 8:8 + d])
    assert out.data_ptr() == wide[:, 8:].data_ptr()
    ref = native.neighbour_attention(q.contiguous(), kk.contiguous(), v.contiguous(), nb.to(torch.int32), mask,
                                     heads, 0.25)
    torch.testing.assert_close(out, ref, atol=0, rtol=0)
    assert (wide[:, :8] == 7.0).all() and (wide[:, 8 + d:] == 7.0).all()  # nothing written outside


@needs_kernels
def test_attention_refuses_what_it_cannot_compute() -> None:
    gen = torch.Generator().manual_seed(6)
    nb, mask = _graph(gen, 30, 8)
    x = torch.randn(30, 32, generator=gen)
    with pytest.raises(ValueError, match="multiple of 16"):
        native.neighbour_attention(x, x, x, nb.to(torch.int32), mask, 4, 1.0)  # head_dim 8
    with pytest.raises(ValueError, match="int32"):
        native.neighbour_attention(x, x, x, nb, mask, 2, 1.0)  # int64 neighbours
    wide = torch.zeros(30, native.MAX_NEIGHBOURS + 1, dtype=torch.int32)
    with pytest.raises(ValueError, match="neighbour slots"):
        native.neighbour_attention(x, x, x, wide, torch.ones_like(wide, dtype=torch.bool), 2, 1.0)
    with pytest.raises(ValueError, match="float32"):
        native.neighbour_attention(x.double(), x.double(), x.double(), nb.to(torch.int32), mask, 2, 1.0)


@needs_kernels
@pytest.mark.parametrize("d", [16, 64, 128, 512])
def test_layer_norm_equals_torch(d: int) -> None:
    gen = torch.Generator().manual_seed(d)
    x = torch.randn(37, d, generator=gen) * 3 + 1
    w, b = torch.randn(d, generator=gen), torch.randn(d, generator=gen)
    torch.testing.assert_close(native.layer_norm(x, w, b, 1e-5), F.layer_norm(x, (d,), w, b, 1e-5),
                               atol=2e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="multiple of 16"):
        native.layer_norm(torch.randn(4, 20), torch.ones(20), torch.zeros(20), 1e-5)


@needs_kernels
@pytest.mark.parametrize("heads, d", [(4, 64), (8, 128), (3, 48)])
def test_pooling_equals_softmax_attention_over_the_real_nodes(heads: int, d: int) -> None:
    gen = torch.Generator().manual_seed(heads + d)
    b, n = 3, 40
    mem = torch.randn(b, n, d, generator=gen)
    qk = torch.randn(b, heads, d, generator=gen)
    mask = torch.rand(b, n, generator=gen) > 0.3
    mask[2] = False  # a graph without real nodes
    out = native.pool_attention(mem, qk, mask, 0.125)
    scores = torch.einsum("bnd,bhd->bhn", mem, qk) * 0.125
    w = torch.softmax(scores.masked_fill(~mask.unsqueeze(1), float("-inf")), dim=-1)
    ref = torch.einsum("bhn,bnd->bhd", w[:2], mem[:2])
    torch.testing.assert_close(out[:2], ref, atol=1e-5, rtol=1e-4)
    assert (out[2] == 0).all()
    with pytest.raises(ValueError, match="node_mask"):
        native.pool_attention(mem, qk, mask.float(), 0.125)


def _logits(net, batch, compiled: bool) -> torch.Tensor:
    net.compiled_kernels = compiled
    with torch.inference_mode():
        trunk = net.inference_trunk()
        assert trunk is not None and trunk.compiled == (compiled and native.available())
        return net(batch)


@needs_kernels
@pytest.mark.parametrize("net_cls", [PolicyNet, QNet])
@pytest.mark.parametrize("cfg", [NetConfig(embed_dim=64, n_heads=4, n_layers=3, ff_dim=256),
                                 NetConfig()], ids=["compact", "paper"])
def test_networks_give_the_torch_kernels_outputs_on_padded_batches(net_cls, cfg) -> None:
    torch.manual_seed(3)
    net = net_cls(cfg).eval()
    rng = np.random.default_rng(3)
    obs = [random_observation(rng, n, 20, n_max=80, critic=True) for n in (9, 64, 31, 2)]
    for batch in [collate(obs)] + [to_tensors(o) for o in obs]:
        torch_out, compiled_out = _logits(net, batch, False), _logits(net, batch, True)
        assert torch.equal(torch.isfinite(torch_out), torch.isfinite(compiled_out))
        finite = torch.isfinite(torch_out)
        torch.testing.assert_close(compiled_out[finite], torch_out[finite], atol=2e-5, rtol=0)


@needs_kernels
def test_shipped_models_choose_the_same_slots_with_both_kernels_on_simulator_states() -> None:
    """The greedy action of both shipped models agrees with torch's kernels at every recorded state."""
    from deepexplore.maps import generate_dungeon
    from deepexplore.planners import NearestFrontierPlanner
    from deepexplore.planners.drl import load_policy
    from deepexplore.sim import Explorer

    nets = [load_policy()[0], load_policy("compact")[0]]
    sim = Explorer(generate_dungeon(11))
    planner = NearestFrontierPlanner()
    planner.reset(sim)
    states = 0
    while not sim.done and sim.graph.n < 230:
        if sim.steps % 6 == 0:
            batch = to_tensors(sim.observation())
            for net in nets:
                a, b = _logits(net, batch, False), _logits(net, batch, True)
                assert int(a[0].argmax()) == int(b[0].argmax())
                finite = torch.isfinite(a)
                torch.testing.assert_close(b[finite], a[finite], atol=1e-4, rtol=0)
            states += 1
        target = planner.plan(sim)
        if target is None:
            break
        sim.move_to(target)
    assert states >= 5


@needs_kernels
@pytest.mark.parametrize("n", [0, 1, 5, 6, 7, 13, 239])
@pytest.mark.parametrize("k, m_panels", [(5, 1), (64, 3), (256, 2)])
def test_packed_product_equals_torch_with_its_epilogues(n: int, k: int, m_panels: int) -> None:
    """Every row tail (the micro-kernel takes 6 rows), strided input rows, bias, ReLU, accumulate."""
    gen = torch.Generator().manual_seed(n * 1000 + k)
    m = m_panels * native.panel_width()
    a = torch.randn(n, k + 3, generator=gen)[:, :k]  # rows 3 floats apart from where k ends
    w = torch.randn(k, m, generator=gen)
    bias = torch.randn(m, generator=gen)
    packed = native.pack_panels(w)
    tol = dict(atol=1e-4 * k ** 0.5, rtol=1e-5)
    torch.testing.assert_close(native.gemm(a, packed), a @ w, **tol)
    torch.testing.assert_close(native.gemm(a, packed, bias, relu=True), torch.relu(a @ w + bias), **tol)
    c = torch.randn(n, m, generator=gen)
    expect = c + a @ w + bias
    assert native.gemm(a, packed, bias, out=c, accumulate=True) is c
    torch.testing.assert_close(c, expect, **tol)


@needs_kernels
def test_packed_product_refuses_what_it_cannot_compute() -> None:
    nr = native.panel_width()
    with pytest.raises(ValueError, match=f"multiple of {nr} output columns"):
        native.pack_panels(torch.zeros(8, nr + 1))
    packed = native.pack_panels(torch.zeros(8, nr))
    with pytest.raises(ValueError, match="pack_panels of a \\(9, m\\)"):
        native.gemm(torch.zeros(4, 9), packed)
    with pytest.raises(ValueError, match="out is required"):
        native.gemm(torch.zeros(4, 8), packed, accumulate=True)
    with pytest.raises(ValueError, match="float32"):
        native.gemm(torch.zeros(4, 8, dtype=torch.float64), packed)


@needs_kernels
@pytest.mark.parametrize("cfg", [NetConfig(embed_dim=64, n_heads=4, n_layers=3, ff_dim=256), NetConfig()])
def test_the_one_call_encoder_equals_the_layer_by_layer_kernels(cfg) -> None:
    """``encode_layers`` (the whole stack in one call) against the same kernels called per
    operation, and against the modules, on a padded batch of real-size graphs."""
    torch.manual_seed(4)
    net = PolicyNet(cfg).eval()
    rng = np.random.default_rng(4)
    batch = collate([random_observation(rng, int(rng.integers(150, 260)), 20, critic=True) for _ in range(3)])
    graph = NeighbourList.from_obs(batch)
    feats = net.input_features(batch["node_features"])
    with torch.no_grad():
        trunk = net.inference_trunk()
        assert trunk.fused is not None, "both shipped sizes must take the one-call encoder"
        fused = trunk.encode(feats, graph)
        trunk.fused = None
        layered = trunk.encode(feats, graph)
    torch.testing.assert_close(fused, layered, atol=2e-5, rtol=1e-5)
    reference = net.encoder(feats, net.index(batch))
    real = batch["node_mask"].bool()
    torch.testing.assert_close(fused[real], reference[real], atol=1e-4, rtol=1e-4)


@needs_kernels
def test_the_one_call_encoder_checks_its_graph() -> None:
    torch.manual_seed(0)
    net = PolicyNet(NetConfig(embed_dim=64, n_heads=4, n_layers=1, ff_dim=256)).eval()
    with torch.no_grad():
        weights = net.inference_trunk().fused
    x = torch.zeros(4, 64)
    mask = torch.ones(4, 2, dtype=torch.bool)
    with pytest.raises(ValueError, match="must lie in \\[0, 4\\)"):
        native.encode_layers(x, weights, torch.tensor([[0, 1], [2, 4], [0, 0], [1, 1]], dtype=torch.int32), mask)
    with pytest.raises(ValueError, match="contiguous \\(n, 64\\) float32"):
        native.encode_layers(torch.zeros(4, 32), weights, torch.zeros(4, 2, dtype=torch.int32), mask)
    with pytest.raises(ValueError, match="int32 and bool"):
        native.encode_layers(x, weights, torch.zeros(4, 2, dtype=torch.int64), mask)


def test_int8_and_odd_sizes_keep_the_layer_by_layer_path() -> None:
    """The one-call encoder is fp32 only, and needs d and ff multiples of the panel width."""
    torch.manual_seed(0)
    net = PolicyNet(NetConfig(embed_dim=64, n_heads=4, n_layers=1, ff_dim=256)).eval()
    net.inference_int8 = True
    with torch.no_grad():
        assert net.inference_trunk().fused is None
    odd = PolicyNet(NetConfig(embed_dim=48, n_heads=3, n_layers=1, ff_dim=48 * 3)).eval()
    with torch.no_grad():
        trunk = odd.inference_trunk()
    assert trunk.fused is None or native.panel_width() == 16


@needs_kernels
def test_neighbour_list_offsets_the_batch() -> None:
    nb = torch.tensor([[[1, 0], [0, 0]], [[1, 1], [0, 1]]])
    mask = torch.tensor([[[True, False], [True, False]], [[True, True], [False, True]]])
    g = NeighbourList(nb, mask)
    assert g.neighbors.dtype == torch.int32 and g.neighbors.tolist() == [[1, 0], [0, 0], [3, 3], [2, 3]]
    assert g.mask.tolist() == mask.reshape(4, 2).tolist()


def test_without_a_compiler_the_networks_fall_back_with_one_warning(monkeypatch, tmp_path) -> None:
    monkeypatch.setattr(native._State, "lib", None)
    monkeypatch.setattr(native._State, "checked", False)
    monkeypatch.setattr(native._State, "reason", "")
    monkeypatch.setenv("DEEPEXPLORE_NATIVE", "1")
    monkeypatch.setenv("DEEPEXPLORE_NATIVE_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    with pytest.warns(RuntimeWarning, match="compiled inference kernels are unavailable.*C compiler"):
        assert not native.available()
    assert "no-such-compiler" in native.unavailable_reason()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # asked again: no second warning
        assert not native.available()
    torch.manual_seed(4)
    net = PolicyNet(NetConfig(embed_dim=64, n_heads=4, n_layers=2, ff_dim=128)).eval()
    batch = to_tensors(random_observation(np.random.default_rng(4), 30, 10))
    with torch.inference_mode():
        assert not net.inference_trunk().compiled
        fast = net(batch)
        net.fast_inference = False
        ref = net(batch)
    finite = torch.isfinite(ref)
    torch.testing.assert_close(fast[finite], ref[finite], atol=1e-5, rtol=0)
    with pytest.raises(RuntimeError, match="unavailable"):
        native.layer_norm(torch.randn(3, 16), torch.ones(16), torch.zeros(16), 1e-5)


@needs_kernels
def test_a_cold_cache_builds_the_library_once_and_loads_it(monkeypatch, tmp_path) -> None:
    monkeypatch.setattr(native._State, "lib", None)
    monkeypatch.setattr(native._State, "checked", False)
    monkeypatch.setenv("DEEPEXPLORE_NATIVE_CACHE", str(tmp_path))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert native.available()
    built = list(tmp_path.glob("inference_kernels-*.so"))
    assert built == [native.library_path(native._compiler())]
    assert not list(tmp_path.glob("*.tmp"))  # the temporary file was renamed, not left behind
    x = torch.randn(5, 32)
    torch.testing.assert_close(native.layer_norm(x, torch.ones(32), torch.zeros(32), 1e-5),
                               F.layer_norm(x, (32,)), atol=2e-5, rtol=1e-5)


def test_the_switch_turns_the_kernels_off_without_a_warning(monkeypatch) -> None:
    monkeypatch.setattr(native._State, "lib", None)
    monkeypatch.setattr(native._State, "checked", False)
    monkeypatch.setenv("DEEPEXPLORE_NATIVE", "0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not native.available()
    assert native.unavailable_reason() == "DEEPEXPLORE_NATIVE=0"


def test_a_library_is_cached_per_cpu(monkeypatch, tmp_path) -> None:
    monkeypatch.setenv("DEEPEXPLORE_NATIVE_CACHE", str(tmp_path))
    cc = native._compiler() or "cc"
    here = native.library_path(cc)
    monkeypatch.setattr(native, "_cpu_signature", lambda: "another CPU")
    assert native.library_path(cc) != here and native.library_path(cc).parent == tmp_path
