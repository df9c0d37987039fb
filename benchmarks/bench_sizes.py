"""Candidate policy sizes, measured side by side: parameters, FLOPs, forward ms, SAC-update s.

    python benchmarks/bench_sizes.py [--maps 4] [--sac-reps 2] [--batch 64]

For each candidate (layers, width d, heads; feed-forward 4d as in the paper) and the shipped
model (``src/deepexplore/checkpoints/drl.pt``, loaded with its weights; the others have
random weights, which do not change the cost):

- **params**: the policy network's parameters.
- **MFLOP**: one decision at 260 nodes and K = 20 slots (the small profile), counted
  *analytically* from the architecture as the planner's packed path runs it
  (``policy/inference.py``: the decoder's and pointer's key projections folded into their
  query): 2 flops per multiply-add of every matmul, the sparse attention as 2 N K d for the
  scores and 2 N K d for the weighted sum, element-wise work (LayerNorm, softmax) left out.
  ``torch.utils.flop_counter.FlopCounterMode`` cannot count it: it misses the SDDMM and counts
  the CSR SpMM as a dense (N H)^2 d/H product. A check line compares its total on the modules'
  path with the analytic count of what it counts.
- **forward ms**: the policy's forward pass as the planner runs it
  (``DRLPlanner.slot_logits``, packed fp32 path, one thread) at the 201-260-node states that
  ``benchmarks/bench_drl.py`` times (recorded as there, ``bench_inference.record_states``);
  candidates interleaved state by state in a rotating order; median, and the median of
  per-state ratios to the shipped size.
- **SAC s**: one full SAC update (actor, twin critics of the same size, targets, optimisers)
  on a batch of ``--batch`` 260-node graphs, ``benchmarks/bench_learner.make_batch``;
  candidates interleaved, one warm-up each, median of ``--sac-reps``. Four node features
  there (the random graphs have four), five in the planner (the shipped model's): the
  difference is one column of the node embedding.

Timings are only comparable within one run: the machine is shared; the load average is printed.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench_inference import cpu_line, in_bin, interleaved, record_states  # noqa: E402
from bench_learner import make_batch  # noqa: E402
from deepexplore.planners.drl import DRLPlanner  # noqa: E402
from deepexplore.policy.batch import random_observation  # noqa: E402
from deepexplore.policy.checkpoint import load_policy  # noqa: E402
from deepexplore.policy.network import NetConfig, PolicyNet  # noqa: E402
from deepexplore.rl.sac import SAC, SACConfig  # noqa: E402
from deepexplore.runtime import configure_allocator  # noqa: E402

N_NODES, K_SLOTS = 260, 20
#: (layers, width, heads); feed-forward 4 x width. The first is the shipped model's size.
CANDIDATES = [(6, 128, 8), (4, 128, 8), (3, 128, 8), (4, 96, 6), (3, 96, 6), (4, 64, 4), (3, 64, 4),
              (3, 64, 8), (2, 64, 4), (3, 32, 2)]


def name_of(cfg: NetConfig) -> str:
    return f"{cfg.n_layers}x{cfg.embed_dim} h{cfg.n_heads} ff{cfg.ff_dim}"


def decision_flops(cfg: NetConfig, n: int = N_NODES, k: int = K_SLOTS) -> int:
    """Matmul flops of one decision on the packed path (module docstring)."""
    d, ff, h = cfg.embed_dim, cfg.ff_dim, cfg.n_heads
    layer = 2 * n * d * d * 4 + 2 * 2 * n * d * ff + 2 * 2 * n * k * d  # q, k, v, out; feed-forward; SDDMM + SpMM
    encoder = 2 * n * cfg.input_dim * d + cfg.n_layers * layer
    # Decoder, keys and values folded: q, W_k^T q, W_v pooled, out (4 d^2), project (4 d^2),
    # scores and pooling over the N nodes per head (4 N d H), feed-forward (4 d ff).
    decoder = 12 * d * d + 4 * n * d * h + 4 * d * ff
    pointer = 2 * d * d + 2 * k * d
    return encoder + decoder + pointer


def flop_counter_check(cfg: NetConfig, n: int = N_NODES, k: int = K_SLOTS) -> tuple[int, int]:
    """(FlopCounterMode's total on the modules' path, the analytic count of what it counts:
    dense matmuls of the modules' path plus the SpMM as a dense product, no SDDMM)."""
    from torch.utils.flop_counter import FlopCounterMode

    net = PolicyNet(cfg.with_(input_dim=4)).eval()
    net.fast_inference = False
    obs = random_observation(np.random.default_rng(0), n, k).to_tensors()
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        net(obs)
    d, ff, h = cfg.embed_dim, cfg.ff_dim, cfg.n_heads
    dense_layer = 2 * n * d * d * 4 + 2 * 2 * n * d * ff + 2 * (n * h) ** 2 * (d // h)
    decoder = 2 * d * d + 2 * 2 * n * d * d + 2 * d * d + 4 * d * ff + 4 * d * d  # q, k and v over N, out, ff, project
    pointer = 2 * k * d * d + 2 * d * d + 2 * k * d
    return int(counter.get_total_flops()), 2 * n * 4 * d + cfg.n_layers * dense_layer + decoder + pointer


def sac_update_times(configs: list[NetConfig], reps: int, batch_size: int) -> list[list[float]]:
    """Seconds of one SAC update per candidate and repetition, candidates interleaved."""
    rng = np.random.default_rng(0)
    batch = make_batch(rng, N_NODES, batch_size)
    learners = [SAC(SACConfig(batch_size=batch_size), cfg.with_(input_dim=4, precision="fp32"), seed=0)
                for cfg in configs]
    for sac in learners:  # warm-up (first touch of memory, lazy inits)
        sac.update(batch)
    out = [[] for _ in configs]
    for rep in range(reps):
        order = list(range(len(configs)))
        order = order[rep % len(order):] + order[: rep % len(order)]
        for i in order:
            t0 = time.perf_counter()
            learners[i].update(batch)
            out[i].append(time.perf_counter() - t0)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--maps", type=int, default=4, help="generated maps to record states on")
    p.add_argument("--reps", type=int, default=2, help="timed forward passes per state and candidate")
    p.add_argument("--max-timed", type=int, default=60, help="at most this many 201-260-node states")
    p.add_argument("--sac-reps", type=int, default=2, help="timed SAC updates per candidate (0: skip)")
    p.add_argument("--batch", type=int, default=64, help="SAC batch size")
    args = p.parse_args()
    torch.set_num_threads(1)
    configure_allocator()
    print(f"CPU: {cpu_line()}")

    shipped, _ = load_policy()
    configs = [shipped.cfg.with_(precision="fp32")]
    for layers, width, heads in CANDIDATES[1:]:
        configs.append(shipped.cfg.with_(n_layers=layers, embed_dim=width, n_heads=heads, ff_dim=4 * width,
                                         precision="fp32"))
    assert (configs[0].n_layers, configs[0].embed_dim, configs[0].n_heads) == CANDIDATES[0], "the shipped size moved"
    torch.manual_seed(0)
    nets = [shipped] + [PolicyNet(cfg).eval() for cfg in configs[1:]]
    planners = {name_of(cfg): DRLPlanner.from_policy(net, precision="fp32") for cfg, net in zip(configs, nets,
                                                                                                strict=True)}

    t0 = time.perf_counter()
    timed = in_bin(record_states(args.maps))
    timed = timed[:: max(1, len(timed) // args.max_timed)][: args.max_timed]
    print(f"{len(timed)} states of 201-260 nodes from {args.maps} maps ({time.perf_counter() - t0:.0f} s)")
    fns = {name: planner.slot_logits for name, planner in planners.items()}
    with torch.inference_mode():
        for fn in fns.values():
            for s in timed[:3]:
                fn(s)
        forward = interleaved(fns, timed, args.reps)
    sac = sac_update_times(configs, args.sac_reps, args.batch) if args.sac_reps else [[float("nan")]] * len(configs)

    base_name = name_of(configs[0])
    base_flops, base_sac = decision_flops(configs[0]), np.median(sac[0])
    print()
    print(f"{'candidate':<25} {'params':>9} {'MFLOP':>7} {'x':>5} | {'forward ms':>10} {'p95':>6} {'x':>5} | "
          f"{'SAC s':>6} {'x':>5}")
    for cfg, net, sac_s in zip(configs, nets, sac, strict=True):
        name = name_of(cfg)
        params = sum(t.numel() for t in net.parameters())
        flops = decision_flops(cfg)
        t = forward[name]
        tag = " (shipped)" if name == base_name else ""
        ratio = np.median(t / forward[base_name])
        print(f"{name + tag:<25} {params:>9,} {flops / 1e6:7.0f} {flops / base_flops:5.2f} | "
              f"{np.median(t) * 1e3:10.2f} {np.percentile(t, 95) * 1e3:6.2f} {ratio:5.2f} | "
              f"{np.median(sac_s):6.2f} {np.median(sac_s) / base_sac:5.2f}")
    counted, predicted = flop_counter_check(configs[0])
    print(f"\nFLOP check ({base_name}, modules' path): FlopCounterMode {counted / 1e6:.0f} MFLOP, analytic count of "
          f"what it counts {predicted / 1e6:.0f} MFLOP ({100 * (counted / predicted - 1):+.1f} %)")
    print(f"forward: {len(timed)} states x {args.reps}, median; x = median per-state ratio to {base_name}. "
          f"SAC: batch {args.batch}, N {N_NODES}, K {K_SLOTS}, median of {args.sac_reps}")
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
