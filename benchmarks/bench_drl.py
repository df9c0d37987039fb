"""Cost of one DRL decision by graph size, on one core: graph update + observation + inference.

    python benchmarks/bench_drl.py [--n 10] [--checkpoint PATH]

States come from nearest-frontier episodes on generated maps (so every graph size is visited
whatever the policy's quality); at each state the timed decision is ``sim.move_to`` (scan,
frontiers, incremental graph) + ``sim.observation()`` + the policy's forward pass and action
choice (``DRLPlanner.plan``). Baseline in the same run: the nearest-frontier decision
(update + Dijkstra) on the same states. Without ``--checkpoint`` an untrained network of the
paper's size is timed (the cost does not depend on the weights).

A second table times the policy's forward pass alone on each state's observation, once through
the modules (the differentiable training path, ``fast_inference = False``) and once through the
packed inference path that the planner uses, alternating which goes first, so that both see the
same machine load (the ratio column is the median of per-state ratios).
"""

from __future__ import annotations

import os

os.environ["NUMBA_NUM_THREADS"] = "1"
os.environ["OMP_NUM_THREADS"] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from deepexplore.maps import generate_dungeon  # noqa: E402
from deepexplore.planners import NearestFrontierPlanner  # noqa: E402
from deepexplore.planners.drl import DRLPlanner  # noqa: E402
from deepexplore.policy.batch import to_tensors  # noqa: E402
from deepexplore.policy.network import PolicyNet  # noqa: E402
from deepexplore.sim import Explorer  # noqa: E402

BINS = [(0, 50, "<=50"), (51, 130, "51-130"), (131, 200, "131-200"), (201, 260, "201-260"), (261, 10**9, ">260")]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=10, help="generated maps")
    p.add_argument("--checkpoint", default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    drl = DRLPlanner(args.checkpoint) if args.checkpoint else DRLPlanner.from_policy(PolicyNet().eval())
    nearest = NearestFrontierPlanner()
    rows = []  # (nodes, update ms, drl ms, nearest ms, reference forward ms, fast forward ms)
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
            forward = forward_times(drl.policy, obs, first_fast=len(rows) % 2 == 1)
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
    print("target: DRL decision median <= 8 ms at 201-260 nodes (authors' code: ~145 ms on this machine)")
    print()
    print("policy forward pass alone: modules (training path) vs packed inference path (planner's)")
    print(f"{'nodes':>8} {'states':>7} {'reference ms':>13} {'p95':>7} {'fast ms':>8} {'p95':>7} {'ratio':>6}")
    for lo, hi, name in BINS:
        sel = a[(a[:, 0] >= lo) & (a[:, 0] <= hi)]
        if not len(sel):
            continue
        ref, fast = sel[:, 4], sel[:, 5]
        print(f"{name:>8} {len(sel):>7} {np.median(ref):>13.2f} {np.percentile(ref, 95):>7.2f} "
              f"{np.median(fast):>8.2f} {np.percentile(fast, 95):>7.2f} {np.median(ref / fast):>6.2f}")
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


@torch.inference_mode()
def forward_times(policy: PolicyNet, obs: dict, first_fast: bool) -> tuple[float, float]:
    """(reference ms, fast ms): one forward pass of each path on ``obs``, in the given order."""
    batch = to_tensors(obs)
    times = {}
    for fast in (first_fast, not first_fast):
        policy.fast_inference = fast
        t0 = time.perf_counter()
        policy(batch)
        times[fast] = (time.perf_counter() - t0) * 1e3
    policy.fast_inference = True
    return times[False], times[True]


if __name__ == "__main__":
    main()
