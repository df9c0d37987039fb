"""The exported policy on ONNX Runtime and OpenVINO: the same greedy actions as torch fp32.

Each installed runtime (``pip install -e '.[fast]'``; ONNX Runtime is also in ``[test]``) runs
the shipped model on recorded states (the observations of a nearest-frontier episode on two
generated maps, as ``benchmarks/bench_inference.py`` records them, plus seeded synthetic
graphs with padded slots, a node without neighbours and a batch) in both exported attention
forms, and must pick torch fp32's greedy slot at >= 99 % of them with close logits. A runtime
whose package is missing is skipped.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deepexplore.graph.informative import NODE_FEATURES
from deepexplore.maps import generate_dungeon
from deepexplore.planners.drl import DRLPlanner
from deepexplore.planners.nearest import NearestFrontierPlanner
from deepexplore.policy import native
from deepexplore.policy.batch import collate, random_observation
from deepexplore.policy.export import ATTENTION, ExportablePolicy, backend_available, example_inputs, make_runner
from deepexplore.sim import Explorer

pytestmark = pytest.mark.filterwarnings("ignore:Sparse CSR tensor support is in beta")

RUNTIMES = [pytest.param(b, marks=pytest.mark.skipif(not backend_available(b), reason=f"{b} not installed"))
            for b in ("onnx", "openvino")]


@pytest.fixture(scope="module")
def reference() -> DRLPlanner:
    return DRLPlanner(precision="fp32")


@pytest.fixture(scope="module")
def states():
    """Recorded states (two nearest-frontier episodes, 40 moves each) and seeded synthetic ones."""
    out = []
    for seed in (0, 1):
        sim = Explorer(generate_dungeon(seed))
        nearest = NearestFrontierPlanner()
        nearest.reset(sim)
        while not sim.done and sim.steps < 40:
            target = nearest.plan(sim)
            if target is None:
                break
            sim.move_to(target)
            out.append(sim.observation())
    rng = np.random.default_rng(7)
    for n in (3, 17, 90, 240):
        obs = random_observation(rng, n, 20, n_max=n + 5)  # padded nodes at the end
        feats = np.zeros((obs.node_features.shape[0], len(NODE_FEATURES)), np.float32)
        feats[:, :4] = obs.node_features
        feats[:, 5] = rng.uniform(-1.0, 1.0, len(feats))  # a frontier cost-to-go field
        obs.node_features = feats
        if n > 3:
            isolated = (int(obs.current) + 1) % n
            obs.neighbor_mask[isolated] = False  # a node without real neighbours attends to itself
        out.append(obs)
    return out


def _greedy(logits: torch.Tensor) -> int:
    return int(torch.argmax(logits))


@pytest.mark.parametrize("attention", ATTENTION)
def test_exportable_module_matches_the_network(reference, states, attention):
    """The export's torch module itself (before any runtime) computes the network's logits."""
    model = ExportablePolicy(reference.policy, attention).eval()
    with torch.inference_mode():
        for obs in states:
            tensors = obs.to_tensors()
            want = reference.policy(tensors)[0]
            got = model(*example_inputs(tensors, reference.policy.cfg.input_dim))[0]
            assert torch.equal(torch.isfinite(want), torch.isfinite(got))  # the same invalid slots
            valid = torch.isfinite(want)
            torch.testing.assert_close(got[valid], want[valid], rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("backend", RUNTIMES)
@pytest.mark.parametrize("attention", ATTENTION)
def test_runtime_agrees_with_torch_fp32(reference, states, backend, attention):
    planner = DRLPlanner(precision="fp32", backend=f"{backend}-{attention}")
    assert planner.inference_path.startswith(f"{backend}-") and planner.inference_path.endswith(attention)
    same, worst = 0, 0.0
    for obs in states:
        want, got = reference.slot_logits(obs), planner.slot_logits(obs)
        assert torch.equal(torch.isfinite(want), torch.isfinite(got))
        valid = torch.isfinite(want)
        worst = max(worst, float((got[valid] - want[valid]).abs().max()))
        same += _greedy(got) == _greedy(want)
    assert same / len(states) >= 0.99, f"{backend}-{attention}: greedy agreement {same}/{len(states)}"
    assert worst < 1e-3


@pytest.mark.parametrize("backend", RUNTIMES)
def test_runtime_takes_a_batch_of_graphs_of_another_size(reference, states, backend):
    """Dynamic batch, node and slot axes: one export serves a padded batch (the shift ensemble)."""
    runner = make_runner(reference.policy, backend)
    batch = collate([dict(s) for s in states[-4:]])
    with torch.inference_mode():
        want = reference.policy(batch)
    got = runner(batch)
    assert got.shape == want.shape
    valid = torch.isfinite(want)
    assert torch.equal(valid, torch.isfinite(got))
    torch.testing.assert_close(got[valid], want[valid], rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("backend", RUNTIMES)
def test_planner_on_a_runtime_explores_as_torch_does(backend):
    """Same decisions along a short episode, and the shift ensemble runs through the runtime."""
    moves = {}
    for name in ("torch", backend):
        planner = DRLPlanner(precision="fp32", backend=name, shifts=3)
        sim = Explorer(generate_dungeon(3))
        planner.reset(sim)
        path = []
        while not sim.done and len(path) < 15:
            target = planner.plan(sim)
            if target is None:
                break
            sim.move_to(target)
            path.append(target)
        moves[name] = path
    assert len(moves["torch"]) == 15 and moves[backend] == moves["torch"]


def test_backend_choices_are_checked():
    with pytest.raises(ValueError, match="backend must be one of"):
        DRLPlanner(precision="fp32", backend="tensorrt")
    with pytest.raises(ValueError, match="backend must be one of"):
        DRLPlanner(precision="fp32", backend="onnx-sparse")
    with pytest.raises(ValueError, match="runs fp32"):
        DRLPlanner(precision="int8", backend="onnx")
    planner = DRLPlanner(precision="fp32")
    assert planner.backend == "torch"
    # The shipped model's heads (d/H = 16) are the compiled kernels' layout: "+native" where they load.
    assert planner.inference_path == ("torch-fp32+native" if native.available() else "torch-fp32")
    planner.policy.compiled_kernels = False
    assert planner.inference_path == "torch-fp32"
