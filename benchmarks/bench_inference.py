"""The policy's forward pass on every CPU inference path, side by side, and their agreement.

    python benchmarks/bench_inference.py [--maps 6] [--checkpoint PATH] [--reps 2]

Paths: the torch packed path in fp32 (``policy/inference.py``, the planner's default here) and
with the int8 encoder (``policy/int8.py``), and an fp32 ONNX export (``policy/export.py``) on
ONNX Runtime and on OpenVINO, each in both exported attention forms ("slots", "dense"); a
runtime whose package is missing is left out with a note (``pip install -e '.[fast]'``).
Every path runs as the planner runs it: ``DRLPlanner(backend=..., precision=...).slot_logits``
on the observation, one thread.

States are recorded as ``benchmarks/bench_drl.py`` records them: nearest-frontier episodes on
``generate_dungeon(seed)`` for seeds 0..maps-1, at most 256 steps, the observation after every
move (:func:`record_states`). Times are taken at the states of 201-260 nodes (bench_drl's bin),
each path once per state and repetition, the order rotated from one state to the next so that
every path sees the same machine load; medians, and the median of per-state ratios to torch
fp32. Agreement: the greedy slot of each path against torch fp32's on *every* recorded state
(the bar is >= 99 %), and the largest logit difference.
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from common import BINS, cpu_line  # noqa: E402
from deepexplore.graph.observation import GraphObs  # noqa: E402
from deepexplore.maps import generate_dungeon  # noqa: E402
from deepexplore.planners.drl import DRLPlanner  # noqa: E402
from deepexplore.planners.nearest import NearestFrontierPlanner  # noqa: E402
from deepexplore.policy.export import ATTENTION, backend_available  # noqa: E402
from deepexplore.sim import Explorer  # noqa: E402

TIMED_BIN = next((lo, hi) for lo, hi, name in BINS if name == "201-260")


def record_states(maps: int, max_steps: int = 256) -> list[GraphObs]:
    """The observations bench_drl.py times: after every move of a nearest-frontier episode on
    each of ``generate_dungeon(0 .. maps-1)``, at most ``max_steps`` moves per episode."""
    states = []
    for seed in range(maps):
        sim = Explorer(generate_dungeon(seed))
        nearest = NearestFrontierPlanner()
        nearest.reset(sim)
        while not sim.done and sim.steps < max_steps:
            target = nearest.plan(sim)
            if target is None:
                break
            sim.move_to(target)
            states.append(sim.observation())
    return states


def in_bin(states: list[GraphObs], lo: int = TIMED_BIN[0], hi: int = TIMED_BIN[1]) -> list[GraphObs]:
    return [s for s in states if lo <= s.num_nodes <= hi]


def interleaved(fns: dict[str, callable], states: list, reps: int) -> dict[str, np.ndarray]:
    """Seconds of ``fns[name](state)`` per (repetition, state), every name once per state in an
    order rotated from state to state; arrays in the same (rep, state) order for every name."""
    names = list(fns)
    out = {n: [] for n in names}
    for rep in range(reps):
        for i, state in enumerate(states):
            r = (i + rep) % len(names)
            for name in names[r:] + names[:r]:
                t0 = time.perf_counter()
                fns[name](state)
                out[name].append(time.perf_counter() - t0)
    return {n: np.array(v) for n, v in out.items()}


def build_paths(checkpoint: str | None, int8: bool) -> tuple[dict[str, DRLPlanner], list[str]]:
    """(name -> planner, notes on paths left out)."""
    paths = {"torch-fp32": DRLPlanner(checkpoint, precision="fp32")}
    notes = []
    if int8:
        paths["torch-int8"] = DRLPlanner(checkpoint, precision="int8")
    for backend in ("onnx", "openvino"):
        if not backend_available(backend):
            notes.append(f"{backend}: package not installed (pip install -e '.[fast]')")
            continue
        for attention in ATTENTION:
            name = f"{backend}-{attention}"
            paths[name] = DRLPlanner(checkpoint, precision="fp32", backend=name)
    return paths, notes


@torch.inference_mode()
def agreement(paths: dict[str, DRLPlanner], states: list[GraphObs]) -> dict[str, tuple[float, float]]:
    """name -> (share of states whose greedy slot equals torch fp32's, largest |logit difference|
    over valid slots)."""
    ref = [paths["torch-fp32"].slot_logits(s) for s in states]
    out = {}
    for name, planner in paths.items():
        same, diff = 0, 0.0
        for r, s in zip(ref, states, strict=True):
            logits = planner.slot_logits(s)
            same += int(torch.argmax(logits)) == int(torch.argmax(r))
            valid = torch.isfinite(r)
            diff = max(diff, float((logits[valid] - r[valid]).abs().max()))
        out[name] = (same / len(states), diff)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--maps", type=int, default=6, help="generated maps to record states on")
    p.add_argument("--checkpoint", default=None, help="policy checkpoint (default: the shipped model)")
    p.add_argument("--reps", type=int, default=2, help="timed passes over the 201-260-node states")
    p.add_argument("--max-timed", type=int, default=80, help="at most this many of those states (evenly spaced)")
    p.add_argument("--no-int8", action="store_true", help="leave out torch int8 (slow without VNNI)")
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"CPU: {cpu_line()}")
    t0 = time.perf_counter()
    states = record_states(args.maps)
    timed = in_bin(states)
    timed = timed[:: max(1, len(timed) // args.max_timed)][: args.max_timed]
    print(f"recorded {len(states)} states on {args.maps} maps in {time.perf_counter() - t0:.0f} s; "
          f"timing {len(timed)} of {TIMED_BIN[0]}-{TIMED_BIN[1]} nodes x {args.reps}")
    paths, notes = build_paths(args.checkpoint, not args.no_int8)
    for note in notes:
        print(f"left out: {note}")
    fns = {name: planner.slot_logits for name, planner in paths.items()}
    with torch.inference_mode():
        for fn in fns.values():  # warm-up: first touch, lazy packing, the runtimes' shape caches
            for s in timed[:3]:
                fn(s)
    times = interleaved(fns, timed, args.reps)
    agree = agreement(paths, states)
    base = times["torch-fp32"]
    print()
    print(f"{'path':<16} {'runs':<26} {'median ms':>9} {'p95 ms':>7} {'x fp32':>7} "
          f"{'greedy agree':>13} {'max |dlogit|':>12}")
    for name, t in times.items():
        share, diff = agree[name]
        print(f"{name:<16} {paths[name].inference_path:<26} {np.median(t) * 1e3:9.2f} "
              f"{np.percentile(t, 95) * 1e3:7.2f} {np.median(t / base):7.2f} "
              f"{100 * share:12.1f}% {diff:12.2e}")
    print(f"agreement over all {len(states)} recorded states ({min(s.num_nodes for s in states)}-"
          f"{max(s.num_nodes for s in states)} nodes); x fp32 = median of per-state ratios; bar: >= 99 % agreement")
    print(f"load average at end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
