"""Cost of one SAC update on real replay batches, with and without packing the batch's real nodes.

    python benchmarks/bench_sac_update.py [--episodes 24] [--updates 6] [--sizes compact,paper]

The replay buffer is filled the way training fills it: ``--episodes`` SAC episodes of the
compact model (``RolloutWorker.sac_episode``, sampling its actions, with the privileged
critic's ground-truth view) on Dungeon-like generated maps, 16-step transitions. Every model
size then makes ``--updates`` updates (batch 64, actor, both critics, targets, KL anchor) on
the same sampled batches, once with ``pack_batches`` (the default: each network encodes only the
batch's real nodes, :func:`deepexplore.policy.network.pack_real_nodes`) and once with every
padded row encoded (the baseline), alternating which goes first. One learner thread, as
``deepexplore train --learner-threads 1``.

The table gives the median seconds per update of each and their ratio, and the share of
real nodes in the batches (the rest is padding up to each batch's largest graph).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from deepexplore.graph.ground_truth import GROUND_TRUTH_FEATURES  # noqa: E402
from deepexplore.planners.drl import load_policy  # noqa: E402
from deepexplore.policy.network import NetConfig, PolicyNet  # noqa: E402
from deepexplore.rl.buffer import ReplayBuffer  # noqa: E402
from deepexplore.rl.sac import SAC, SACConfig  # noqa: E402
from deepexplore.rl.train import _make_worker  # noqa: E402
from deepexplore.rl.train_config import TrainConfig  # noqa: E402

SIZES = {"compact": NetConfig(embed_dim=64, n_heads=4, n_layers=3, ff_dim=256), "paper": NetConfig()}


def fill_buffer(episodes: int, seed: int) -> ReplayBuffer:
    cfg = TrainConfig(run_dir="unused", maps="generated", seed=seed, n_step=16)
    actor, _ = load_policy("compact")
    worker = _make_worker(0, cfg, actor.cfg.to_dict(), teacher=None, max_steps=cfg.episode_steps)
    worker.set_weights(actor.state_dict(), 0)
    buffer = ReplayBuffer(10_000, n_step=cfg.n_step, gamma=cfg.gamma)
    for _ in range(episodes):
        buffer.add_episode(worker.sac_episode("ground_truth")["transitions"])
    return buffer


def learner(size: NetConfig, pack: bool, seed: int) -> SAC:
    actor = PolicyNet(size)
    sac = SAC(SACConfig(anchor_kl=0.3), size, actor=actor, seed=seed,
              critic_net_config=size.with_(input_dim=GROUND_TRUTH_FEATURES))
    for net in (sac.actor, sac.critic1, sac.critic2, sac.target1, sac.target2, sac.anchor):
        net.pack_batches = pack
    return sac


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=24, help="SAC episodes that fill the replay buffer")
    p.add_argument("--updates", type=int, default=6, help="timed updates per setting and size")
    p.add_argument("--sizes", default="compact,paper", help=f"model sizes, of {', '.join(SIZES)}")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(1)
    sizes = [s.strip() for s in args.sizes.split(",") if s.strip()]
    unknown = [s for s in sizes if s not in SIZES]
    if unknown:
        raise SystemExit(f"unknown size(s) {', '.join(unknown)}: choose from {', '.join(SIZES)}")
    t0 = time.perf_counter()
    buffer = fill_buffer(args.episodes, args.seed)
    print(f"replay buffer: {len(buffer)} transitions from {args.episodes} episodes in {time.perf_counter() - t0:.0f} s")
    rng = np.random.default_rng(args.seed)
    batches = [buffer.sample(64, rng) for _ in range(args.updates + 1)]
    real = {key: float(np.mean([b[key]["node_mask"].float().mean() for b in batches]))
            for key in ("obs", "next_obs", "critic_obs")}
    print("real nodes in the batches: " + ", ".join(f"{k} {v:.0%}" for k, v in real.items()))
    print(f"{'size':>8} {'padded s/update':>16} {'packed s/update':>16} {'padded/packed':>14}")
    for name in sizes:
        sacs = {pack: learner(SIZES[name], pack, args.seed) for pack in (True, False)}
        for sac in sacs.values():
            sac.update(batches[0])  # warm-up (allocator, kernels)
        times: dict[bool, list[float]] = {True: [], False: []}
        for i, batch in enumerate(batches[1:]):
            for pack in ((True, False) if i % 2 == 0 else (False, True)):
                t = time.perf_counter()
                sacs[pack].update(batch)
                times[pack].append(time.perf_counter() - t)
        padded, packed = np.median(times[False]), np.median(times[True])
        print(f"{name:>8} {padded:>16.3f} {packed:>16.3f} {padded / packed:>14.2f}")


if __name__ == "__main__":
    main()
