"""Learner and policy-inference timings, fp32 vs the bf16 option, on one CPU thread (and on a GPU).

    python benchmarks/bench_learner.py [--sizes 50 130 260] [--reps 3] [--batch 64]
        [--net '{"n_layers": 3, "embed_dim": 64, "n_heads": 4, "ff_dim": 256}'] [--devices cpu cuda]

For each graph size N it times one full SAC update (batch of B transitions: actor forward
+ backward on obs, actor forward on next_obs, both critics forward + backward and both
target critics forward on N-node critic graphs, optimiser steps) and one ``PolicyNet.act``
on a single N-node observation padded to N_max = 360 like the env's. fp32 and bf16 runs are
interleaved in the same process (so load drift hits both alike) and reported as the minimum
and median over repetitions, with bf16 / fp32 ratios (< 1 means bf16 is faster).

With ``--devices cpu cuda`` the same updates also run on the GPU (fp32, timed between
``torch.cuda.synchronize`` calls, the batch copied to the GPU inside the timing as
``train --device cuda`` does), with a GPU / CPU ratio: the updates/s a GPU learner buys.
``--net`` sizes the networks (default: the paper's, 6 x 128).

Timings are only comparable within one run: the cores of a shared machine may be busy; the
load average printed before and after says how busy they were.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from deepexplore.policy.batch import belief_critic_observation, collate, random_observation  # noqa: E402
from deepexplore.rl.sac import SAC, SACConfig  # noqa: E402
from deepexplore.rl.train_config import check_device  # noqa: E402
from deepexplore.runtime import configure_allocator  # noqa: E402

K = 20
N_MAX = 360


def make_batch(rng: np.random.Generator, n: int, batch: int) -> dict:
    """A learner batch: informative graphs and (separate) critic graphs of n nodes."""

    def graphs(critic: bool) -> list[dict]:
        out = []
        for _ in range(batch):
            o = random_observation(rng, n, K, n_max=N_MAX)
            out.append(belief_critic_observation(o) if critic else o)
        return out

    return {
        "obs": collate(graphs(False)),
        "critic_obs": collate(graphs(True)),
        "next_obs": collate(graphs(False)),
        "next_critic_obs": collate(graphs(True)),
        "action": torch.from_numpy(rng.integers(0, 5, size=batch)),  # slots 0-4 are always real
        "reward": torch.from_numpy(rng.normal(size=batch).astype(np.float32)),
        "done": torch.zeros(batch),
    }


def timed(fn, reps: int, device: torch.device | None = None) -> list[float]:
    sync = torch.cuda.synchronize if device is not None and device.type == "cuda" else (lambda: None)
    out = []
    for _ in range(reps):
        sync()
        t0 = time.perf_counter()
        fn()
        sync()
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[50, 130, 260])
    ap.add_argument("--reps", type=int, default=3, help="timed SAC updates per size and precision")
    ap.add_argument("--act-reps", type=int, default=60, help="timed act() calls per size and precision")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    ap.add_argument("--no-mallopt", action="store_true", help="leave glibc malloc at its defaults")
    ap.add_argument("--net", default="{}", help="network sizes as JSON: n_layers, embed_dim, n_heads, ff_dim")
    ap.add_argument("--devices", nargs="+", default=["cpu"], help="learner devices to time (cpu, cuda)")
    args = ap.parse_args()
    sizes = json.loads(args.net)
    unknown = set(sizes) - {"n_layers", "embed_dim", "n_heads", "ff_dim"}
    if unknown:
        ap.error(f"--net: unknown keys {sorted(unknown)}; use n_layers, embed_dim, n_heads, ff_dim")
    try:
        gpus = [check_device(d) for d in args.devices if d != "cpu"]
    except ValueError as e:
        ap.error(str(e))

    torch.set_num_threads(args.threads)
    if args.no_mallopt:
        os.environ["DEEPEXPLORE_NO_MALLOPT"] = "1"
    tuned = configure_allocator()
    amx = getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)()
    bf16_isa = getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)()
    print(f"torch {torch.__version__}, {args.threads} thread(s), CPU capability "
          f"{torch.backends.cpu.get_cpu_capability()}, AMX tiles: {amx}, AVX512-BF16: {bf16_isa}, "
          f"malloc tuned: {tuned}")
    print(f"load average before: {os.getloadavg()[0]:.2f}")

    rng = np.random.default_rng(0)
    sac_config = SACConfig(batch_size=args.batch, **sizes)
    sac = SAC(sac_config, seed=0)
    rows = []
    for n in args.sizes:
        batch = make_batch(rng, n, args.batch)
        obs = random_observation(rng, n, K, n_max=N_MAX)
        upd = {p: [] for p in args.precisions}
        act = {p: [] for p in args.precisions}
        for p in args.precisions:  # warm-up (first touch of memory, lazy inits)
            sac.set_precision(p)
            sac.update(batch)
            for _ in range(5):
                sac.actor.act(obs)
        for _ in range(args.reps):
            for p in args.precisions:
                sac.set_precision(p)
                upd[p] += timed(lambda batch=batch: sac.update(batch), 1)
        for _ in range(max(args.act_reps // 10, 1)):
            for p in args.precisions:
                sac.set_precision(p)
                act[p] += timed(lambda obs=obs: sac.actor.act(obs), 10)
        for p in args.precisions:
            rows.append((n, p, min(upd[p]), float(np.median(upd[p])), min(act[p]), float(np.median(act[p]))))
    sac.set_precision("fp32")

    base = {(r[0]): r for r in rows if r[1] == "fp32"}
    print()
    print(f"{'N':>4} {'precision':>9} | {'update min s':>12} {'median s':>9} {'x fp32':>7} | "
          f"{'act min ms':>10} {'median ms':>9} {'x fp32':>7}")
    print("-" * 82)
    for n, p, umin, umed, amin, amed in rows:
        b = base.get(n)
        ur = f"{umin / b[2]:7.2f}" if b else "      -"
        ar = f"{amin / b[4]:7.2f}" if b else "      -"
        print(f"{n:>4} {p:>9} | {umin:12.3f} {umed:9.3f} {ur} | {amin * 1e3:10.2f} {amed * 1e3:9.2f} {ar}")
    net = f"d {sac_config.embed_dim}, {sac_config.n_layers} layers, {sac_config.n_heads} heads"
    if gpus:
        gpu_rows(gpus, sac_config, rng, args, {n: r[2] for n, r in base.items()})
    print(f"\nload average after: {os.getloadavg()[0]:.2f}  (update: batch {args.batch}, K {K}, "
          f"{net}; act: one graph padded to {N_MAX})")


def gpu_rows(gpus: list[torch.device], sac_config: SACConfig, rng: np.random.Generator, args,
             cpu_min: dict[int, float]) -> None:
    """The same fp32 updates with the learner on each GPU, against the CPU's minimum."""
    print(f"\n{'N':>4} {'device':>9} | {'update min s':>12} {'median s':>9} {'x cpu':>7} | {'updates/s':>9}")
    print("-" * 62)
    for dev in gpus:
        sac = SAC(sac_config, seed=0, device=dev)
        print(f"({dev}: {torch.cuda.get_device_name(dev)})")
        for n in args.sizes:
            batch = make_batch(rng, n, args.batch)  # on the CPU, as the replay buffer samples it
            sac.update(batch)  # warm-up: CUDA context, kernels, caching allocator
            t = timed(lambda batch=batch, sac=sac: sac.update(batch), args.reps, dev)
            ratio = f"{min(t) / cpu_min[n]:7.2f}" if n in cpu_min else "      -"
            print(f"{n:>4} {str(dev):>9} | {min(t):12.3f} {float(np.median(t)):9.3f} {ratio} | {1 / min(t):9.2f}")


if __name__ == "__main__":
    main()
