"""The policy as a graph for other inference runtimes: ONNX export, ONNX Runtime and OpenVINO.

:class:`ExportablePolicy` computes what :class:`~deepexplore.policy.network.PolicyNet` computes
(its logits over the robot's neighbour slots: encoder, global decoder, pointer head, the
``10 tanh`` clipping and the -inf of invalid slots) with operators every exporter knows. Batch
B, node count N and neighbour slots K are dynamic axes of the exported graph, so one file
serves every graph size and the planner's shift ensemble. Same math as the modules up to float
rounding: the decoder and the pointer fold their key projection into the query as
:class:`~deepexplore.policy.inference.InferenceTrunk` does, and
``tests/test_inference_backends.py`` checks logits and greedy actions.

The sparse CSR kernels of :mod:`deepexplore.policy.attention` have no ONNX equivalent, so the
neighbour attention is written two ways (``attention``), both exact:

- ``"dense"``: every pair's score (one (N, N) matmul per head), a -inf bias off the graph's
  edges, a softmax over N. OpenVINO fuses this pattern; its cost grows as N^2.
- ``"slots"``: the same pair scores, of which each row keeps its K slots (gather), a softmax
  over K, scattered back into a dense row for the value matmul: less softmax work, which is
  what ONNX Runtime is slowest at.

A third way, gathering each node's K neighbour keys and values ((B, N, K, d)), is what the
attention module's docstring warns about; it measured slowest on both runtimes (in one run on
the 2-core Skylake-SP: ONNX Runtime 2.0x, OpenVINO 3.5x the torch path). Why these runtimes at
all: ``benchmarks/bench_inference.py`` compares them with the torch paths on the planner's
states, so that the choice is a measurement on the machine at hand. On the machine measured
so far (docs/results.md) the torch packed path is the fastest, its sparse attention being
cheaper than either dense form, so the runtimes are a selectable option
(``drl:backend=onnx``, ``drl:backend=openvino-slots``), not the default.

Runners (:class:`OnnxRuntimePolicy`, :class:`OpenVINOPolicy`) take the planner's batch of
tensors (:meth:`~deepexplore.graph.observation.GraphObs.to_tensors`) and return the logits as
a torch tensor, so the planner calls them where it calls the network (:func:`make_runner`).
Both runtimes are optional packages (the ``fast`` extra); importing this module needs neither.
"""

from __future__ import annotations

import math
import os
import tempfile
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

#: The exported graph's inputs, in order, and their dtypes (the network indexes with int64).
INPUT_NAMES = ("node_features", "neighbors", "neighbor_mask", "node_mask", "current")
INPUT_DTYPES = {"node_features": np.float32, "neighbors": np.int64, "neighbor_mask": np.bool_,
                "node_mask": np.bool_, "current": np.int64}
#: The backends a planner can run on: the packed torch path, and the two runtimes.
BACKENDS = ("torch", "onnx", "openvino")
#: The exported neighbour attention's forms (module docstring).
ATTENTION = ("dense", "slots")
#: Each runtime's faster form, by ``benchmarks/bench_inference.py`` (which times both).
DEFAULT_ATTENTION = {"onnx": "slots", "openvino": "dense"}
_PACKAGES = {"onnx": "onnxruntime", "openvino": "openvino"}
ONNX_OPSET = 17


def _ln(norm: nn.LayerNorm) -> tuple[Tensor, Tensor, float]:
    return norm.weight.detach().clone(), norm.bias.detach().clone(), float(norm.eps)


class ExportablePolicy(nn.Module):
    """A frozen copy of a ``PolicyNet``'s weights whose forward pass exports to ONNX.

    ``forward(node_features (B, N, input_dim), neighbors (B, N, K) int64, neighbor_mask
    (B, N, K) bool, node_mask (B, N) bool, current (B,) int64) -> logits (B, K)``, -inf at the
    robot's invalid slots, like ``PolicyNet.forward``. ``attention``: see :data:`ATTENTION`.
    """

    def __init__(self, policy: nn.Module, attention: str = "dense"):
        super().__init__()
        if attention not in ATTENTION:
            raise ValueError(f"attention must be one of {ATTENTION}, not {attention!r}")
        self.attention = attention
        cfg = policy.cfg
        self.input_dim, self.d, self.heads = cfg.input_dim, cfg.embed_dim, cfg.n_heads
        self.dh = self.d // self.heads
        self.tanh_clip = float(cfg.tanh_clip)
        enc, dec = policy.encoder, policy.decoder
        w = lambda m: m.weight.detach().clone()  # noqa: E731
        self.embed_w, self.embed_b = w(enc.embed), enc.embed.bias.detach().clone()
        self.layers = []
        for layer in enc.layers:
            a, ff = layer.attn, layer.ff
            self.layers.append((_ln(layer.norm1), w(a.q), w(a.k), w(a.v), w(a.out), _ln(layer.norm2),
                                w(ff.fc1), ff.fc1.bias.detach().clone(), w(ff.fc2), ff.fc2.bias.detach().clone()))
        self.dec_ln1, self.dec_ln2 = _ln(dec.norm1), _ln(dec.norm2)
        self.dec_q = w(dec.q)
        self.dec_k = w(dec.k).view(self.heads, self.dh, self.d)                  # (H, dh, d)
        self.dec_v = w(dec.v).view(self.heads, self.dh, self.d)                  # (H, dh, d)
        self.dec_out = w(dec.out)
        self.dec_fc1, self.dec_fc1_b = w(dec.ff.fc1), dec.ff.fc1.bias.detach().clone()
        self.dec_fc2, self.dec_fc2_b = w(dec.ff.fc2), dec.ff.fc2.bias.detach().clone()
        self.project_w, self.project_b = w(dec.project), dec.project.bias.detach().clone()
        # (d, d): h* @ pointer = W_k^T W_q h* / sqrt(d), the pointer's compatibility query.
        self.pointer = (w(policy.pointer_q).t() @ w(policy.pointer_k)) / math.sqrt(self.d)

    def _layer_norm(self, x: Tensor, norm: tuple[Tensor, Tensor, float]) -> Tensor:
        return F.layer_norm(x, (self.d,), norm[0], norm[1], eps=norm[2])  # a constant shape: exportable

    def forward(self, node_features: Tensor, neighbors: Tensor, neighbor_mask: Tensor, node_mask: Tensor,
                current: Tensor) -> Tensor:
        b, n, k = neighbors.shape
        d, heads, dh = self.d, self.heads, self.dh
        # The attention's support as NeighbourIndex builds it: padded slots point at the node
        # itself with a -inf score; a node without any real neighbour attends to itself alone.
        own = torch.arange(n, dtype=torch.int64).view(1, n, 1)
        cols = torch.where(neighbor_mask, neighbors, own)
        empty = ~neighbor_mask.any(dim=-1, keepdim=True)
        first = torch.arange(k, dtype=torch.int64).view(1, 1, k) == 0
        support = neighbor_mask | (empty & first)
        scale = 1.0 / math.sqrt(dh)
        if self.attention == "slots":
            cols_h = cols.unsqueeze(1).expand(b, heads, n, k)  # (B, H, N, K)
            bias = torch.zeros(b, 1, n, k, dtype=torch.float32).masked_fill(~support.unsqueeze(1), float("-inf"))
        else:
            # log(how many real slots of row i lead to node j): -inf off the graph's edges, and a
            # duplicate slot counts twice, as in the sparse kernels.
            counts = torch.zeros(b, n, n, dtype=torch.float32).scatter_add(2, cols, support.to(torch.float32))
            bias = torch.log(counts).unsqueeze(1)  # (B, 1, N, N)

        x = F.linear(node_features, self.embed_w, self.embed_b)  # (B, N, d)
        for ln1, wq, wk, wv, wo, ln2, fc1, fc1_b, fc2, fc2_b in self.layers:
            h = self._layer_norm(x, ln1)
            q, kk, v = (F.linear(h, wt).view(b, n, heads, dh).transpose(1, 2) for wt in (wq, wk, wv))
            scores = torch.matmul(q, kk.transpose(2, 3))  # (B, H, N, N): 2 N^2 d flops
            if self.attention == "slots":
                weights = torch.softmax(torch.gather(scores, 3, cols_h) * scale + bias, dim=-1)  # over K
                spread = torch.zeros_like(scores).scatter_add(3, cols_h, weights)
            else:
                spread = torch.softmax(scores * scale + bias, dim=-1)  # over N, -inf off the edges
            o = torch.matmul(spread, v).transpose(1, 2).reshape(b, n, d)  # (B, N, d)
            x = x + F.linear(o, wo)
            f = self._layer_norm(x, ln2)
            x = x + F.linear(F.relu(F.linear(f, fc1, fc1_b)), fc2, fc2_b)

        # Global decoder: the current node attends to every real node (keys/values folded).
        ar = torch.arange(b, dtype=torch.int64)
        rows = ar * n + current  # the robot's row of each graph in (B*N, ...)
        current_h = x.reshape(b * n, d).index_select(0, rows)  # (B, d)
        mem = self._layer_norm(x, self.dec_ln1)
        q = F.linear(mem.reshape(b * n, d).index_select(0, rows), self.dec_q).view(b, heads, 1, dh)
        qk = torch.matmul(q, self.dec_k).squeeze(2)  # (B, H, d): W_k,h^T q_h
        scores = torch.matmul(mem, qk.transpose(1, 2)) * scale  # (B, N, H)
        scores = scores.masked_fill(~node_mask.unsqueeze(-1), float("-inf"))
        w_dec = torch.softmax(scores, dim=1)
        pooled = torch.matmul(w_dec.transpose(1, 2), mem)  # (B, H, d)
        attn = torch.matmul(self.dec_v.unsqueeze(0), pooled.unsqueeze(-1)).reshape(b, d)  # W_v,h pooled_h
        hd = current_h + F.linear(attn, self.dec_out)
        f = self._layer_norm(hd, self.dec_ln2)
        hd = hd + F.linear(F.relu(F.linear(f, self.dec_fc1, self.dec_fc1_b)), self.dec_fc2, self.dec_fc2_b)
        h_star = F.linear(torch.cat([hd, current_h], dim=-1), self.project_w, self.project_b)

        # Pointer head over the current node's neighbour slots.
        nbr = neighbors.reshape(b * n, k).index_select(0, rows)  # (B, K)
        valid = neighbor_mask.reshape(b * n, k).index_select(0, rows)
        keys = x.reshape(b * n, d).index_select(0, (nbr + (ar * n).view(b, 1)).reshape(-1)).view(b, k, d)
        u = torch.matmul(keys, torch.matmul(h_star, self.pointer).unsqueeze(-1)).squeeze(-1)
        logits = self.tanh_clip * torch.tanh(u)
        return logits.masked_fill(~valid, float("-inf"))


def example_inputs(obs: Mapping[str, Tensor], input_dim: int) -> tuple[Tensor, ...]:
    """The exported graph's inputs, in :data:`INPUT_NAMES` order, from a batch of tensors
    (``GraphObs.to_tensors`` / ``collate``): node features cut to the network's ``input_dim``,
    indices int64, masks bool, ``current`` (B,)."""
    feats = obs["node_features"]
    if feats.shape[-1] < input_dim:
        raise ValueError(f"the network reads {input_dim} node features but the observation has {feats.shape[-1]}")
    b = feats.shape[0]
    node_mask = obs.get("node_mask")
    if node_mask is None:
        node_mask = torch.ones(feats.shape[:2], dtype=torch.bool)
    return (feats[..., :input_dim].float().contiguous(), obs["neighbors"].to(torch.int64).contiguous(),
            obs["neighbor_mask"].to(torch.bool).contiguous(), node_mask.to(torch.bool).contiguous(),
            obs["current"].reshape(b).to(torch.int64).contiguous())


def _probe_inputs(input_dim: int) -> tuple[Tensor, ...]:
    """A small synthetic graph to trace the export with (values do not matter, shapes are dynamic)."""
    from deepexplore.policy.batch import random_observation

    obs = random_observation(np.random.default_rng(0), n_nodes=30, k=8)
    tensors = obs.to_tensors()
    feats = torch.zeros(1, tensors["node_features"].shape[1], input_dim)
    width = min(input_dim, tensors["node_features"].shape[-1])
    feats[..., :width] = tensors["node_features"][..., :width]
    return example_inputs({**tensors, "node_features": feats}, input_dim)


def export_onnx(policy: nn.Module, path: str | os.PathLike, attention: str = "dense") -> Path:
    """Write ``policy`` (a ``PolicyNet``) as an ONNX graph with dynamic batch, node and slot
    axes; returns the path. The TorchScript exporter (``dynamo=False``): it needs the ``onnx``
    package but not onnxscript."""
    path = Path(path)
    model = ExportablePolicy(policy, attention).eval()
    axes = {"node_features": {0: "batch", 1: "nodes"}, "neighbors": {0: "batch", 1: "nodes", 2: "slots"},
            "neighbor_mask": {0: "batch", 1: "nodes", 2: "slots"}, "node_mask": {0: "batch", 1: "nodes"},
            "current": {0: "batch"}, "logits": {0: "batch", 1: "slots"}}
    with torch.no_grad(), warnings.catch_warnings():
        # The TorchScript exporter warns that it is deprecated; the torch.export-based one would
        # need onnxscript as a further package.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(model, _probe_inputs(policy.cfg.input_dim), str(path), input_names=list(INPUT_NAMES),
                          output_names=["logits"], dynamic_axes=axes, opset_version=ONNX_OPSET, dynamo=False)
    return path


def _numpy_inputs(obs: Mapping[str, Tensor], input_dim: int) -> dict[str, np.ndarray]:
    return {name: t.numpy() for name, t in zip(INPUT_NAMES, example_inputs(obs, input_dim), strict=True)}


class OnnxRuntimePolicy:
    """The policy on ONNX Runtime's CPU provider: ``runner(obs_tensors) -> logits (B, K)``."""

    backend = "onnx"

    def __init__(self, policy: nn.Module, threads: int = 1, attention: str = DEFAULT_ATTENTION["onnx"]):
        import onnxruntime as ort  # optional: pip install 'deepexplore[fast]'

        self.input_dim = policy.cfg.input_dim
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = int(threads)
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        with tempfile.TemporaryDirectory() as tmp:
            model = export_onnx(policy, Path(tmp) / "policy.onnx", attention).read_bytes()
        self.session = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
        self.attention, self.version = attention, ort.__version__

    def __call__(self, obs: Mapping[str, Tensor]) -> Tensor:
        (out,) = self.session.run(["logits"], _numpy_inputs(obs, self.input_dim))
        return torch.from_numpy(out)


class OpenVINOPolicy:
    """The policy on OpenVINO's CPU plugin, in f32 (no bf16/int8 hint): ``runner(obs_tensors) -> logits``."""

    backend = "openvino"

    def __init__(self, policy: nn.Module, threads: int = 1, attention: str = DEFAULT_ATTENTION["openvino"]):
        import openvino as ov  # optional: pip install 'deepexplore[fast]'

        self.input_dim = policy.cfg.input_dim
        core = ov.Core()
        with tempfile.TemporaryDirectory() as tmp:
            model = core.read_model(str(export_onnx(policy, Path(tmp) / "policy.onnx", attention)))
            self.compiled = core.compile_model(model, "CPU", {
                "INFERENCE_NUM_THREADS": int(threads), "PERFORMANCE_HINT": "LATENCY",
                "INFERENCE_PRECISION_HINT": "f32", "NUM_STREAMS": 1})
        self.request = self.compiled.create_infer_request()
        self.attention, self.version = attention, ov.get_version().split("-")[0]  # "2026.4.1-22982-<hash>-..."

    def __call__(self, obs: Mapping[str, Tensor]) -> Tensor:
        result = self.request.infer(_numpy_inputs(obs, self.input_dim))
        return torch.from_numpy(np.array(result[self.compiled.output(0)]))


def backend_available(backend: str) -> bool:
    """Whether ``backend``'s packages are installed (torch always is): its runtime and ``onnx``,
    with which the graph is exported. Found, not imported: a broken install still counts."""
    import importlib.util

    if backend == "torch":
        return True
    for package in ("onnx", _PACKAGES[backend]):
        try:
            if importlib.util.find_spec(package) is None:
                return False
        except (ImportError, ValueError):  # a parent package that fails, or a module set to None
            return False
    return True


#: What to run when a runtime's package is missing or cannot be imported.
INSTALL_HINT = "pip install 'deepexplore[fast]'"


def check_backend_packages(backend: str) -> None:
    """Import what ``backend`` (``"onnx"`` or ``"openvino"``) needs, ``onnx`` (the exporter) and
    its runtime; raise ValueError naming the package, why it failed (not installed, or broken:
    the import's own error) and the install command, instead of the import's traceback."""
    import importlib

    for package in ("onnx", _PACKAGES[backend]):
        try:
            importlib.import_module(package)
        except Exception as e:  # ImportError, and whatever a broken native extension raises on import
            missing = isinstance(e, ModuleNotFoundError) and (e.name or "").split(".")[0] == package
            if missing:
                raise ValueError(f"DRL planner backend {backend!r} needs the {package} package, which is not "
                                 f"installed: {INSTALL_HINT}") from None
            raise ValueError(f"DRL planner backend {backend!r} needs the {package} package, which is installed but "
                             f"cannot be imported ({type(e).__name__}: {e}); reinstall it: pip install "
                             f"--force-reinstall 'deepexplore[fast]', or leave the backend at torch") from None


def make_runner(policy: nn.Module, backend: str, threads: int = 1):
    """A callable ``obs_tensors -> logits`` running ``policy`` on ``backend``: one of
    :data:`BACKENDS`, a runtime optionally with its exported attention form (``"onnx-dense"``,
    ``"openvino-slots"``; default :data:`DEFAULT_ATTENTION`). ``"torch"`` is the network itself
    (its packed inference path). The runtimes copy the weights when built: a network trained
    further later is not seen."""
    if backend == "torch":
        return policy
    name, _, attention = backend.partition("-")
    if name not in BACKENDS or (attention and attention not in ATTENTION):
        forms = ", ".join(f"{b}-{a}" for b in BACKENDS[1:] for a in ATTENTION)
        raise ValueError(f"DRL planner backend must be one of {', '.join(BACKENDS)} (or {forms}), not {backend!r} "
                         "(e.g. drl:backend=onnx)")
    check_backend_packages(name)
    runner = OnnxRuntimePolicy if name == "onnx" else OpenVINOPolicy
    return runner(policy, threads=threads, attention=attention or DEFAULT_ATTENTION[name])
