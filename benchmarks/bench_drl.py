"""Cost of one DRL decision by graph size, on one core: graph update + observation + inference.

    python benchmarks/bench_drl.py [--n 10] [--checkpoint PATH]

States come from nearest-frontier episodes on generated maps (so every graph size is visited
whatever the policy's quality); at each state the timed decision is ``sim.move_to`` (scan,
frontiers, incremental graph) + ``sim.observation()`` + the policy's forward pass and action
choice (``DRLPlanner.plan``). Baseline in the same run: the nearest-frontier decision
(update + Dijkstra) on the same states. Without ``--checkpoint`` an untrained network of the
paper's size is timed (the cost does not depend on the weights).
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
    rows = []  # (nodes, update ms, drl ms, nearest ms)
    for seed in range(args.n):
        sim = Explorer(generate_dungeon(seed))
        drl.reset(sim)
        nearest.reset(sim)
        drl.plan(sim)  # warm-up (numba, torch)
        while not sim.done and sim.steps < 256:
            t0 = time.perf_counter()
            drl.plan(sim)
            t1 = time.perf_counter()
            target = nearest.plan(sim)
            t2 = time.perf_counter()
            if target is None:
                break
            sim.move_to(target)
            sim.observation()
            t3 = time.perf_counter()
            rows.append((sim.graph.n, (t3 - t2) * 1e3, (t1 - t0) * 1e3, (t2 - t1) * 1e3))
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


if __name__ == "__main__":
    main()
