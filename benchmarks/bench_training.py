"""Training throughput: environment steps/s and learner updates/s, with 0 and 2 Ray workers.

    python benchmarks/bench_training.py [--seconds 120] [--workers 0,2]

Each setting runs the real SAC phase (paper-size networks, batch 64, 8 updates per episode)
for a fixed wall-clock budget in a fresh temporary run directory, with learning starting
after 128 steps so that updates happen within the budget; throughput is read from the run's
counters. With 0 workers rollouts and updates alternate in one process; with workers the
rollouts overlap the learner.
"""

from __future__ import annotations

import argparse
import tempfile
import time

from deepexplore.policy.checkpoint import load_checkpoint
from deepexplore.rl.train import train
from deepexplore.rl.train_config import TrainConfig


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=120)
    p.add_argument("--workers", default="0,2")
    p.add_argument("--maps", default="generated")
    args = p.parse_args()
    rows = []
    for w in [int(x) for x in args.workers.split(",")]:
        with tempfile.TemporaryDirectory() as d:
            cfg = TrainConfig(run_dir=f"{d}/run", workers=w, maps=args.maps, sac_episodes=10**6,
                              learning_starts=128, max_hours=args.seconds / 3600, eval_maps=1,
                              eval_minutes=1e9, checkpoint_minutes=1e9, precision="fp32")
            t0 = time.time()
            run = train(cfg)
            wall = time.time() - t0
            c = load_checkpoint(run / "checkpoint.pt")["counters"]
            rows.append((w, c["train_seconds"], c["sac_episodes"], c["env_steps"], c["sac_updates"], wall))
    print(f"{'workers':>7} {'seconds':>8} {'episodes':>9} {'env steps':>10} {'updates':>8} "
          f"{'env steps/s':>12} {'updates/s':>10}")
    for w, s, e, st, u, _ in rows:
        print(f"{w:>7} {s:>8.0f} {e:>9} {st:>10} {u:>8} {st / s:>12.2f} {u / s:>10.3f}")


if __name__ == "__main__":
    main()
