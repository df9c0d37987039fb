"""Int8 inference path: the numba quantisation kernels, the int8 blocks, the planner option."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from deepexplore.graph.observation import to_tensors
from deepexplore.policy import int8
from deepexplore.policy.batch import collate, random_observation
from deepexplore.policy.network import NetConfig, PolicyNet, QNet

pytestmark = [pytest.mark.filterwarnings("ignore:Sparse CSR tensor support is in beta"),
              pytest.mark.usefixtures("one_thread")]  # tests/conftest.py



def _relerr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


def test_quantize_rows_scales_and_rounding() -> None:
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(37, 96, generator=gen) * torch.linspace(0.01, 50, 37).view(-1, 1)
    x[3] = 0.0  # an all-zero row
    x[5, 7] = -1000.0  # the row's max magnitude is a negative entry
    q, scale = int8.quantize_rows(x)
    assert q.dtype == torch.int8 and q.shape == x.shape
    expected = x.abs().amax(dim=1).numpy() / 127
    expected[3] = 1.0
    np.testing.assert_allclose(scale, expected, rtol=1e-6)
    assert int(q[5, 7]) == -127 and bool((q[3] == 0).all())
    # Round to nearest: the reconstruction is within half a step of every entry.
    recon = q.float() * torch.from_numpy(scale).view(-1, 1)
    assert bool(((recon - x).abs() <= torch.from_numpy(scale).view(-1, 1) * 0.5 * (1 + 1e-5)).all())


def test_quantized_linear_concatenates_and_reconstructs_weights() -> None:
    torch.manual_seed(1)
    a, b = torch.nn.Linear(16, 24, bias=False), torch.nn.Linear(16, 8)
    ql = int8.QuantizedLinear.from_linear(a, b)
    w = torch.cat([a.weight, b.weight]).detach().t()  # (in, out)
    assert ql.weight.shape == (16, 32) and ql.weight.is_contiguous()
    recon = ql.weight.float() * torch.from_numpy(ql.scale)
    assert bool(((recon - w).abs() <= torch.from_numpy(ql.scale) * 0.5 * (1 + 1e-5)).all())
    np.testing.assert_array_equal(ql.bias, np.concatenate([np.zeros(24, np.float32), b.bias.detach().numpy()]))


def test_int8_blocks_match_fp32() -> None:
    torch.manual_seed(2)
    d, ff, n = 64, 256, 53
    norm = torch.nn.LayerNorm(d)
    torch.nn.init.uniform_(norm.weight, 0.5, 1.5)
    torch.nn.init.uniform_(norm.bias, -0.2, 0.2)
    fc1, fc2 = torch.nn.Linear(d, ff), torch.nn.Linear(ff, d)
    q, k, v = (torch.nn.Linear(d, d, bias=False) for _ in range(3))
    x = torch.randn(n, d) * 3 + 0.5
    ln = (norm.weight.detach(), norm.bias.detach(), norm.eps)
    with torch.no_grad():
        ref_ff = fc2(torch.relu(fc1(norm(x))))
        out = int8.feed_forward_(x.clone(), ln, int8.QuantizedLinear.from_linear(fc1),
                                 int8.QuantizedLinear.from_linear(fc2)) - x
        assert _relerr(out, ref_ff) < 0.03
        parts = int8.norm_projections(x, ln, int8.QuantizedLinear.from_linear(q, k, v), 3)
        h = F.layer_norm(x, (d,), *ln[:2], eps=ln[2])
        assert parts.shape == (3, n, d) and all(p.is_contiguous() for p in parts)
        for got, lin in zip(parts, (q, k, v), strict=True):
            assert _relerr(got, lin(h)) < 0.02


def _both_precisions(net, batch):
    with torch.inference_mode():
        net.inference_int8 = False
        ref = net(batch)
        net.inference_int8 = True
        got = net(batch)
        net.inference_int8 = False
    return ref, got


@pytest.mark.parametrize("net_cls", [PolicyNet, QNet])
def test_int8_network_keeps_masks_and_stays_close_on_padded_batches(net_cls) -> None:
    torch.manual_seed(3)
    net = net_cls(NetConfig()).eval()
    rng = np.random.default_rng(3)
    obs = [random_observation(rng, n, 20, critic=True) for n in (1, 2, 37, 120)]
    for batch in [collate(obs)] + [to_tensors(o) for o in obs]:
        ref, got = _both_precisions(net, batch)
        assert torch.equal(torch.isfinite(ref), torch.isfinite(got))
        finite = torch.isfinite(ref)
        if net_cls is QNet:
            finite &= batch["action_mask"].bool()
        assert _relerr(got[finite], ref[finite]) < 0.05


@pytest.mark.slow
def test_shipped_model_int8_decisions_agree_with_fp32() -> None:
    from deepexplore.maps import generate_dungeon
    from deepexplore.planners import NearestFrontierPlanner
    from deepexplore.planners.drl import load_policy
    from deepexplore.sim import Explorer

    net, _ = load_policy()
    agree, errors = [], []
    for seed in (3, 4):
        sim = Explorer(generate_dungeon(seed))
        planner = NearestFrontierPlanner()
        planner.reset(sim)
        while not sim.done and sim.steps < 80:
            ref, got = _both_precisions(net, to_tensors(sim.observation()))
            finite = torch.isfinite(ref)
            errors.append(_relerr(got[finite], ref[finite]))
            agree.append(int(torch.argmax(ref)) == int(torch.argmax(got)))
            target = planner.plan(sim)
            if target is None:
                break
            sim.move_to(target)
    assert len(agree) >= 60
    # Measured on these states: ~1 % median logit error, disagreement only at near-ties.
    assert np.median(errors) < 0.03 and np.mean(agree) >= 0.95


def test_planner_precision_option() -> None:
    from deepexplore.planners import make_planner
    from deepexplore.planners.drl import DRLPlanner
    from deepexplore.policy.precision import resolve_precision

    assert resolve_precision("auto", inference=True) in ("int8", "fp32")
    assert make_planner("drl:precision='fp32'").policy.inference_int8 is False
    planner = make_planner("drl:precision='int8'")
    assert planner.precision == "int8" and planner.policy.inference_int8 is True
    with pytest.raises(ValueError, match="precision must be 'auto', 'int8' or 'fp32'"):
        make_planner("drl:precision='fp16'")
    # Wrapping a network that training keeps using does not switch it to int8.
    net = PolicyNet(NetConfig(embed_dim=32, n_heads=4, n_layers=2, ff_dim=64)).eval()
    assert DRLPlanner.from_policy(net).precision == "fp32" and net.inference_int8 is False
    # Switching precision repacks the cached weights.
    batch = to_tensors(random_observation(np.random.default_rng(0), 30, 8))
    with torch.inference_mode():
        net(batch)
        packed = net._inference[3]
        net.inference_int8 = True
        net(batch)
        assert net._inference[3] is not packed and net._inference[3].int8_layers is not None
