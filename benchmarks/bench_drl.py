"""Cost of one DRL decision by graph size, on one core: graph update + observation + inference.

    python benchmarks/bench_drl.py [--n 10] [--checkpoint PATH]

States come from nearest-frontier episodes on generated maps (so every graph size is visited
whatever the policy's quality); at each state the timed decision is ``sim.move_to`` (scan,
frontiers, incremental graph) + ``sim.observation()`` + the policy's forward pass and action
choice (``DRLPlanner.plan``). Baseline in the same run: the nearest-frontier decision
(update + Dijkstra) on the same states. Without ``--checkpoint`` an untrained network of the
paper's size is timed (the cost does not depend on the weights).

The planner runs at its default precision (``auto``: int8 feed-forward blocks where the CPU
has VNNI, see ``deepexplore.policy.int8``); ``--precision fp32`` times the exact path instead.

A second table times the policy's forward pass alone on each state's observation through the
modules (the differentiable training path, ``fast_inference = False``), the packed fp32
inference path, and the packed path with int8 feed-forward blocks, rotating which goes first,
so that all see the same machine load (ratio columns are medians of per-state ratios).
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

from deepexplore.graph.observation import to_tensors  # noqa: E402
from deepexplore.maps import generate_dungeon  # noqa: E402
from deepexplore.planners import NearestFrontierPlanner  # noqa: E402
from deepexplore.planners.drl import DRLPlanner  # noqa: E402
from deepexplore.policy.network import PolicyNet  # noqa: E402
from deepexplore.sim import Explorer  # noqa: E402

BINS = [(0, 50, "<=50"), (51, 130, "51-130"), (131, 200, "131-200"), (201, 260, "201-260"), (261, 10**9, ">260")]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=10, help="generated maps")
    p.add_argument("--checkpoint", default=None)
    p.add_argument("--precision", default="auto", help="the planner's: auto, int8 or fp32")
    args = p.parse_args()
    torch.set_num_threads(1)
    if args.checkpoint:
        drl = DRLPlanner(args.checkpoint, precision=args.precision)
    else:
        drl = DRLPlanner.from_policy(PolicyNet().eval(), precision=args.precision)
    print(f"planner precision: {drl.precision}")
    nets = {}
    for name, int8 in (("fp32", False), ("int8", True)):
        nets[name] = copy.deepcopy(drl.policy)
        nets[name].inference_int8 = int8
    nearest = NearestFrontierPlanner()
    rows = []  # (nodes, update ms, drl ms, nearest ms, reference / fp32 / int8 forward ms)
    print(f"load average at start: {' '.join(f'{x:.2f}' for x in os.getloadavg())} ({os.cpu_count()} cores)")
    for seed in range(args.n):
        sim = Explorer(generate_dungeon(seed))
        drl.reset(sim)
        nearest.reset(sim)
        drl.plan(sim)  # warm-up (numba, torch)
        while not sim.done and sim.steps < 256:
            # A fresh decision at every state: the planner may keep its previous waypoint (or a
            # fallback's) across calls and skip the network, but the robot here is driven by the
            # nearest-frontier planner, so a kept DRL waypoint would time a no-op.
            drl.reset(sim)
            t0 = time.perf_counter()
            drl.plan(sim)
            t1 = time.perf_counter()
            target = nearest.plan(sim)
            t2 = time.perf_counter()
            if target is None:
                break
            sim.move_to(target)
            obs = sim.observation()
            t3 = time.perf_counter()
            forward = forward_times(nets, obs, rotation=len(rows) % 3)
            rows.append((sim.graph.n, (t3 - t2) * 1e3, (t1 - t0) * 1e3, (t2 - t1) * 1e3, *forward))
    a = np.array(rows)
    print(f"{'nodes':>8} {'states':>7} {'update ms':>10} {'DRL decision ms':>16} {'p95':>7} "
          f"{'nearest decision ms':>20} {'DRL/nearest':>12}")
    for lo, hi, name in BINS:
        sel = a[(a[:, 0] >= lo) & (a[:, 0] <= hi)]
        if not len(sel):
            continue
        drl_ms = sel[:, 1] + sel[:, 2]
        near_ms = sel[:, 1] + sel[:, 3]
        print(f"{name:>8} {len(sel):>7} {np.median(sel[:, 1]):>10.2f} {np.median(drl_ms):>16.2f} "
              f"{np.percentile(drl_ms, 95):>7.2f} {np.median(near_ms):>20.2f} "
              f"{np.median(drl_ms) / np.median(near_ms):>12.1f}")
    print("target: DRL decision median <= 8 ms at 201-260 nodes "
          "(authors' code: ~145 ms on the Ice Lake machine of docs/results.md)")
    print()
    print("policy forward pass alone: modules (training path) vs packed inference path, fp32 and int8")
    print(f"{'nodes':>8} {'states':>7} {'reference ms':>13} {'packed fp32 ms':>15} {'packed int8 ms':>15} "
          f"{'ref/fp32':>9} {'fp32/int8':>10}")
    for lo, hi, name in BINS:
        sel = a[(a[:, 0] >= lo) & (a[:, 0] <= hi)]
        if not len(sel):
            continue
        ref, fp32, int8 = sel[:, 4], sel[:, 5], sel[:, 6]
        print(f"{name:>8} {len(sel):>7} {np.median(ref):>13.2f} {np.median(fp32):>15.2f} {np.median(int8):>15.2f} "
              f"{np.median(ref / fp32):>9.2f} {np.median(fp32 / int8):>10.2f}")
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


@torch.inference_mode()
def forward_times(nets: dict[str, PolicyNet], obs: dict, rotation: int) -> tuple[float, float, float]:
    """(reference ms, packed fp32 ms, packed int8 ms): one forward pass of each on ``obs``."""
    batch = to_tensors(obs)
    paths = [("reference", nets["fp32"], False), ("fp32", nets["fp32"], True), ("int8", nets["int8"], True)]
    paths = paths[rotation:] + paths[:rotation]
    times = {}
    for name, net, fast in paths:
        net.fast_inference = fast
        t0 = time.perf_counter()
        net(batch)
        times[name] = (time.perf_counter() - t0) * 1e3
        net.fast_inference = True
    return times["reference"], times["fp32"], times["int8"]


if __name__ == "__main__":
    main()
