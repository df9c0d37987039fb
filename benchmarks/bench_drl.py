"""Cost of one DRL decision by graph size, on one core: graph update + observation + inference.

    python benchmarks/bench_drl.py [--n 10] [--checkpoint PATH [PATH ...]] [--precision auto]

States come from nearest-frontier episodes on generated maps (so every graph size is visited
whatever the policy's quality). At each state:

- ``update``: ``sim.move_to`` (scan, frontiers, incremental graph), which every planner pays;
- each model's decision: ``update`` + ``DRLPlanner.plan`` from a fresh planner state (the
  observation, the policy's forward pass and the action choice), the models in rotating order
  so that all see the same machine load;
- the baseline in the same run: ``update`` + the nearest-frontier planner's ``plan``.

The observation (``sim.observation()``, node features with the graph path length, neighbour
arrays) is part of ``plan`` and counted once; it is also timed on its own (``obs ms``).

Several ``--checkpoint`` paths (or names: ``shipped``, ``compact``) time several models on
the same states in one run: the figure to compare is their ratio. Without ``--checkpoint`` an
untrained network of the paper's size is timed (the cost does not depend on the weights).

To time the code an AVX2 CPU without AVX-512 runs, on a CPU with it:
``ATEN_CPU_CAPABILITY=avx2 MKL_ENABLE_INSTRUCTIONS=AVX2 DEEPEXPLORE_NATIVE_ARCH=haswell``.

Each model is also timed with torch's sparse kernels in place of the compiled ones
(``deepexplore.policy.native``), as "<model> [torch]": the compiled kernels' baseline on the
same states (``--compiled-only`` leaves these rows out).

The planners run at ``--precision`` (``auto``: int8 feed-forward blocks where the CPU has
VNNI, see ``deepexplore.policy.int8``; ``fp32`` the exact path). A second table times each
model's forward pass alone through the modules (the differentiable training path,
``fast_inference = False``), the packed fp32 inference path with the compiled kernels and
with torch's, and, unless ``--no-int8``, the packed path with int8 feed-forward blocks (slow
without VNNI), rotating which goes first (ratio columns are medians of per-state ratios).
"""

from __future__ import annotations

import os

os.environ["NUMBA_NUM_THREADS"] = "1"
os.environ["OMP_NUM_THREADS"] = "1"

import argparse  # noqa: E402
import copy  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from common import BINS, cpu_line  # noqa: E402
from deepexplore.graph.observation import to_tensors  # noqa: E402
from deepexplore.maps import generate_dungeon  # noqa: E402
from deepexplore.planners import NearestFrontierPlanner  # noqa: E402
from deepexplore.planners.drl import DRLPlanner  # noqa: E402
from deepexplore.policy import native  # noqa: E402
from deepexplore.policy.network import PolicyNet  # noqa: E402
from deepexplore.sim import Explorer  # noqa: E402


def _models(args) -> dict[str, DRLPlanner]:
    if not args.checkpoint:
        base = {"untrained 6x128": DRLPlanner.from_policy(PolicyNet().eval(), precision=args.precision)}
    else:
        if len(set(args.checkpoint)) < len(args.checkpoint):
            raise SystemExit(f"--checkpoint lists a model twice ({' '.join(args.checkpoint)}): list each once")
        # Labels are file names unless two share one (runs' policy.pt): then the paths as given.
        labels = [os.path.basename(c) for c in args.checkpoint]
        if len(set(labels)) < len(labels):
            labels = list(args.checkpoint)
        # "shipped" is the default model (checkpoint None); other names and paths load as given.
        base = {label: DRLPlanner(None if c == "shipped" else c, precision=args.precision)
                for label, c in zip(labels, args.checkpoint, strict=True)}
    if args.compiled_only:
        return base
    # Each model again with torch's sparse kernels: the baseline of the compiled ones, same states.
    models = {}
    for label, planner in base.items():
        models[label] = planner
        torch_path = copy.deepcopy(planner)
        torch_path.policy.compiled_kernels = False
        models[f"{label} [torch]"] = torch_path
    return models


def _fwd_nets(planner: DRLPlanner, int8: bool) -> dict[str, PolicyNet]:
    """The packed paths to time: compiled kernels ("fp32"), torch's sparse kernels ("fp32 torch"),
    and int8 (compiled kernels) unless left out."""
    nets = {"fp32": copy.deepcopy(planner.policy)}
    nets["fp32"].inference_int8 = False
    nets["fp32"].compiled_kernels = True
    nets["fp32 torch"] = copy.deepcopy(nets["fp32"])
    nets["fp32 torch"].compiled_kernels = False
    if int8:
        nets["int8"] = copy.deepcopy(nets["fp32"])
        nets["int8"].inference_int8 = True
    return nets


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=10, help="generated maps")
    p.add_argument("--checkpoint", nargs="+", default=None,
                   help="policy checkpoints (paths or the names shipped, compact), timed side by side")
    p.add_argument("--precision", default="auto", help="the planners': auto, int8 or fp32")
    p.add_argument("--no-int8", action="store_true", help="leave the int8 forward pass out of the second table")
    p.add_argument("--compiled-only", action="store_true",
                   help="leave out the rows with torch's sparse kernels ('[torch]', the compiled kernels' baseline)")
    args = p.parse_args()
    torch.set_num_threads(1)
    models = _models(args)
    names = list(models)
    fwd = {name: _fwd_nets(m, not args.no_int8) for name, m in models.items() if not name.endswith(" [torch]")}
    nearest = NearestFrontierPlanner()
    print(f"CPU: {cpu_line()}")
    print("planners' precision: " + ", ".join(f"{n} {m.precision}" for n, m in models.items()))
    mkl = os.environ.get("MKL_ENABLE_INSTRUCTIONS", "default")
    kernels = f"loaded, {native.arch_flag()}" if native.available() else f"unavailable: {native.unavailable_reason()}"
    print(f"compiled kernels: {kernels}; MKL instructions: {mkl}")
    # Per state: nodes, update ms, obs ms, nearest plan ms, then per model its plan ms.
    rows: list[list[float]] = []
    forward: dict[str, list[dict[str, float]]] = {n: [] for n in fwd}
    for seed in range(args.n):
        sim = Explorer(generate_dungeon(seed))
        nearest.reset(sim)
        for m in models.values():
            m.reset(sim)
            m.plan(sim)  # warm-up (numba, torch)
        while not sim.done and sim.steps < 256:
            # A fresh decision at every state: the planner may keep its previous waypoint (or a
            # fallback's) across calls and skip the network, but the robot here is driven by the
            # nearest-frontier planner, so a kept DRL waypoint would time a no-op.
            order = names[len(rows) % len(names):] + names[: len(rows) % len(names)]
            plan_ms = {}
            for name in order:
                models[name].reset(sim)
                t0 = time.perf_counter()
                models[name].plan(sim)
                plan_ms[name] = (time.perf_counter() - t0) * 1e3
            t0 = time.perf_counter()
            target = nearest.plan(sim)
            t1 = time.perf_counter()
            if target is None:
                break
            sim.move_to(target)
            t2 = time.perf_counter()
            obs = sim.observation()
            t3 = time.perf_counter()
            rows.append([sim.graph.n, (t2 - t1) * 1e3, (t3 - t2) * 1e3, (t1 - t0) * 1e3]
                        + [plan_ms[n] for n in names])
            batch = to_tensors(obs)
            for name in fwd:
                forward[name].append(forward_times(fwd[name], batch, rotation=len(rows)))
    a = np.array(rows)
    _decision_table(a, names)
    for i, name in enumerate(fwd):
        _forward_table(a[:, 0], forward[name], name, first=i == 0)
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


def _decision_table(a: np.ndarray, names: list[str]) -> None:
    """Median decision ms per model and bin, with nearest's in the same run."""
    head = f"{'nodes':>8} {'states':>7} {'update ms':>10} {'obs ms':>7} {'nearest ms':>11}"
    for name in names:
        head += f" | {name[:22]:>22} {'p95':>6} {'/nearest':>8}"
    print(head)
    for lo, hi, label in BINS:
        sel = a[(a[:, 0] >= lo) & (a[:, 0] <= hi)]
        if not len(sel):
            continue
        near = sel[:, 1] + sel[:, 3]
        line = (f"{label:>8} {len(sel):>7} {np.median(sel[:, 1]):>10.2f} {np.median(sel[:, 2]):>7.2f} "
                f"{np.median(near):>11.2f}")
        for i in range(len(names)):
            drl = sel[:, 1] + sel[:, 4 + i]
            ratio = np.median(drl) / np.median(near)
            line += f" | {np.median(drl):>22.2f} {np.percentile(drl, 95):>6.2f} {ratio:>8.2f}"
        print(line)
    print("decision = update + the planner's plan (observation and forward pass included, counted once); "
          "issue 18's bar: <= 5 ms median at 201-260 nodes")
    print()


def _forward_table(nodes: np.ndarray, times: list[dict[str, float]], name: str, first: bool) -> None:
    if first:
        print("policy forward pass alone: modules (training path), the packed inference path with the compiled "
              "kernels (fp32) and with torch's sparse kernels (fp32 torch), and int8")
    paths = list(times[0])
    cols = {p: np.array([t[p] for t in times]) for p in paths}
    # ratio columns: medians of per-state ratios, each against the compiled fp32 path
    ratios = [("ref/fp32", "reference", "fp32"), ("torch/fp32", "fp32 torch", "fp32")]
    if "int8" in paths:
        ratios.append(("fp32/int8", "fp32", "int8"))
    print(f"[{name}] {'nodes':>8} {'states':>7} " + " ".join(f"{p + ' ms':>14}" for p in paths)
          + "".join(f" {label:>10}" for label, _, _ in ratios))
    for lo, hi, label in BINS:
        sel = (nodes >= lo) & (nodes <= hi)
        if not sel.any():
            continue
        line = f"{'':>{len(name) + 2}} {label:>8} {int(sel.sum()):>7} " + " ".join(
            f"{np.median(cols[p][sel]):>14.2f}" for p in paths)
        line += "".join(f" {np.median(cols[a][sel] / cols[b][sel]):>10.2f}" for _, a, b in ratios)
        print(line)


@torch.inference_mode()
def forward_times(nets: dict[str, PolicyNet], batch: dict, rotation: int) -> dict[str, float]:
    """{path: ms} for one forward pass on ``batch`` (an observation's tensors) through the
    modules ("reference") and each packed path of ``nets`` ("fp32", "fp32 torch", "int8"), in
    rotating order."""
    paths = [("reference", nets["fp32"], False)] + [(name, net, True) for name, net in nets.items()]
    r = rotation % len(paths)
    times = {}
    for name, net, fast in paths[r:] + paths[:r]:
        net.fast_inference = fast
        t0 = time.perf_counter()
        net(batch)
        times[name] = (time.perf_counter() - t0) * 1e3
        net.fast_inference = True
    return {name: times[name] for name, _, _ in paths}


if __name__ == "__main__":
    main()
