"""Imitation (DAgger) update cost with rehearsal: one mixed batch against separately collated parts.

    python benchmarks/bench_imitation.py [--reps 10] [--batch 64] [--fraction 0.5]

A large-profile DAgger stage rehearses small-map labels: part of each batch are sparse graphs
of ~20 nodes (10 sparse neighbours + repairs, 13 slots), the rest small-map graphs of ~250
nodes (k = 20). ``collate`` pads a batch to its largest graph, so one mixed batch pays the
250-node attention for every sample; ``ImitationDataset.sample`` collates the two parts apart
and ``bc_update`` sums their losses (the same step: tests/test_imitation.py checks it). Both
ways are timed interleaved in one process on the same samples (one thread, the paper's network
sizes) and reported as min / median seconds per update and their ratio.

Timings are only comparable within one run: the load average printed before and after says
how busy the shared machine was.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from deepexplore.policy.batch import collate, random_observation  # noqa: E402
from deepexplore.policy.network import NetConfig, PolicyNet  # noqa: E402
from deepexplore.rl.imitation import bc_update  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=10, help="timed updates per way")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--fraction", type=float, default=0.5, help="rehearsed share of the batch")
    ap.add_argument("--new-nodes", type=int, default=20, help="nodes of a new (large-profile sparse) graph")
    ap.add_argument("--old-nodes", type=int, default=250, help="nodes of a rehearsed (small-map) graph")
    ap.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    args = ap.parse_args()
    if not 0.0 < args.fraction < 1.0:
        ap.error(f"--fraction must be strictly between 0 and 1 (a batch with two parts), got {args.fraction}")

    torch.set_num_threads(1)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    print(f"torch {torch.__version__}, 1 thread, precision {args.precision}")
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    n_old = int(round(args.batch * args.fraction))
    new = [random_observation(rng, args.new_nodes, 13) for _ in range(args.batch - n_old)]
    old = [random_observation(rng, args.old_nodes, 20) for _ in range(n_old)]
    labels = lambda obs: torch.zeros(len(obs), dtype=torch.int64)  # noqa: E731 - slot 0 is always real
    ways = {
        "mixed": [(collate(new + old), labels(new + old))],
        "parts": [(collate(new), labels(new)), (collate(old), labels(old))],
    }
    net = PolicyNet(NetConfig(precision=args.precision)).train()
    # lr 0: the weights, hence the work, stay the same across repetitions.
    opt = torch.optim.Adam(net.parameters(), lr=0.0)
    for parts in ways.values():  # warm-up
        bc_update(net, opt, parts, grad_clip=10.0)
    times: dict[str, list[float]] = {w: [] for w in ways}
    for _ in range(args.reps):
        for way, parts in ways.items():
            t0 = time.perf_counter()
            bc_update(net, opt, parts, grad_clip=10.0)
            times[way].append(time.perf_counter() - t0)

    print()
    print(f"{'batch':>6} {'way':>6} | {'min s':>7} {'median s':>9} {'x mixed':>8}")
    print("-" * 44)
    base = min(times["mixed"])
    for way, ts in times.items():
        print(f"{args.batch:>6} {way:>6} | {min(ts):7.3f} {float(np.median(ts)):9.3f} {min(ts) / base:8.2f}")
    print(f"\nload average after: {os.getloadavg()[0]:.2f}  ({args.batch - n_old} graphs of {args.new_nodes} "
          f"nodes + {n_old} of {args.old_nodes}; d 128, 6 layers)")


if __name__ == "__main__":
    main()
