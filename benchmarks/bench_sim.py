"""Cost of one simulator decision step at the paper's settings, by graph size, on one core.

One step = ``sim.move_to(node)`` (drive along the edge, 720-ray lidar scan, incremental frontier
update, incremental informative-graph update with utilities) followed by ``sim.observation()``
(the graph as arrays); ``--critic`` adds ``sim.critic_observation`` (the ground-truth graph).
The planner's own decision is not timed. Steps come from nearest-frontier episodes.

Baseline in the same run: on every ``--rebuild-every``-th state, a from-scratch
``FrontierMap`` + ``InformativeGraph.rebuild_all`` on the same belief (what a simulator without
incremental updates pays for frontiers + graph alone, without the scan or the arrays).

    python benchmarks/bench_sim.py                       # 20 generated maps
    python benchmarks/bench_sim.py --maps ../shared/maps/dungeon-train --n 100
    python benchmarks/bench_sim.py --critic
"""

from __future__ import annotations

import os

# One core: set before numba / numpy import their thread pools.
os.environ["NUMBA_NUM_THREADS"] = "1"
os.environ["OMP_NUM_THREADS"] = "1"
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import gc  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from deepexplore.config import SMALL  # noqa: E402
from deepexplore.graph import InformativeGraph  # noqa: E402
from deepexplore.maps import generate_dungeon, list_map_specs, load_map  # noqa: E402
from deepexplore.planners import NearestFrontierPlanner  # noqa: E402
from deepexplore.sensing import FrontierMap  # noqa: E402
from deepexplore.sim import Explorer  # noqa: E402

# Graph-size bins (number of nodes after the step) and the authors' code on this machine.
BINS = [(0, 50, "<=50"), (51, 130, "51-130"), (131, 200, "131-200"), (201, 260, "201-260"),
        (261, 10**9, ">260")]
AUTHORS_MS = {"<=50": 88.0, "201-260": 145.0}
TARGET_BIN, TARGET_MS = "201-260", 3.0


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def pin_one_core() -> str:
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (no sched_setaffinity)"
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return f"pinned to CPU {cpu}"


def rebuild_ms(sim: Explorer) -> float:
    """A from-scratch frontier map + informative graph on the sim's current belief."""
    cfg = sim.config
    t0 = time.perf_counter()
    fm = FrontierMap(sim.belief, cfg.frontier_block)
    g = InformativeGraph(sim.map.shape, sim.map.start, cfg)
    g.visited_keys[:] = sim.graph.visited_keys
    g.rebuild_all(sim.belief, fm)
    return (time.perf_counter() - t0) * 1e3


def run_map(gridmap, critic: bool, rebuild_every: int, max_steps: int):
    """One nearest-frontier episode: (nodes, wall ms, CPU ms) per step, (nodes, rebuild ms) samples."""
    sim = Explorer(gridmap, SMALL)
    if critic:
        _ = sim.ground_truth.graph  # built once per map, not per step
    planner = NearestFrontierPlanner()
    planner.reset(sim)
    steps, rebuilds = [], []
    gc.collect()
    while not sim.done and sim.steps < max_steps:
        target = planner.plan(sim)
        if target is None:
            break
        c0 = time.thread_time()
        t0 = time.perf_counter()
        sim.move_to(int(target))
        obs = sim.observation()
        if critic:
            sim.critic_observation(obs)
        ms = (time.perf_counter() - t0) * 1e3
        cpu_ms = (time.thread_time() - c0) * 1e3
        n = sim.graph.n
        steps.append((n, ms, cpu_ms))
        if rebuild_every > 0 and sim.steps % rebuild_every == 0:
            rebuilds.append((n, rebuild_ms(sim)))
    return steps, rebuilds, sim.done


def warm_up(critic: bool) -> None:
    """Compile every numba kernel (first calls compile or load the cache) before timing."""
    sim = Explorer(generate_dungeon(10**6), SMALL)
    planner = NearestFrontierPlanner()
    planner.reset(sim)
    for _ in range(10):
        t = planner.plan(sim)
        if t is None:
            break
        sim.move_to(int(t))
        obs = sim.observation()
        if critic:
            sim.critic_observation(obs)
    rebuild_ms(sim)


def binned(samples, column=1):
    out = {}
    arr = np.array(samples, dtype=float)
    arr = arr.reshape(len(samples), -1) if len(samples) else np.zeros((0, 3))
    for lo, hi, label in BINS:
        out[label] = arr[(arr[:, 0] >= lo) & (arr[:, 0] <= hi), column]
    return out


def fmt(v, spec=".2f", width=8):
    return f"{'—':>{width}}" if v is None else f"{v:>{width}{spec}}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--maps", default="generated", help="'generated' or a directory of Dungeon PNG / ROS maps")
    ap.add_argument("--n", type=int, default=20, help="number of maps (default 20)")
    ap.add_argument("--critic", action="store_true", help="also time sim.critic_observation in each step")
    ap.add_argument("--rebuild-every", type=int, default=5, help="time a full rebuild every k-th state (0: never)")
    ap.add_argument("--max-steps", type=int, default=SMALL.max_steps)
    ap.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    args = ap.parse_args(argv)

    pinned = "not pinned" if args.no_pin else pin_one_core()
    specs = list_map_specs(args.maps, args.n)
    warm_up(args.critic)

    all_steps, all_rebuilds, done = [], [], 0
    t_start = time.perf_counter()
    for spec in specs:
        steps, rebuilds, ok = run_map(load_map(spec), args.critic, args.rebuild_every, args.max_steps)
        all_steps += steps
        all_rebuilds += rebuilds
        done += ok
    wall = time.perf_counter() - t_start

    import numba
    what = "move_to + observation" + (" + critic_observation" if args.critic else "")
    print(f"deepexplore simulator step: {what}")
    print(f"maps: {args.maps} x {len(specs)} ({done} completed), nearest-frontier episodes, "
          f"{len(all_steps)} steps, {len(all_rebuilds)} rebuilds, {wall:.1f} s")
    print(f"machine: {cpu_name()}, {pinned}, NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}, "
          f"python {platform.python_version()}, numba {numba.__version__}, numpy {np.__version__}")
    print()
    s_bins, c_bins, r_bins = binned(all_steps), binned(all_steps, 2), binned(all_rebuilds)
    head = (f"{'nodes':>8} {'steps':>6} {'median ms':>10} {'p95 ms':>8} {'max ms':>8} {'cpu med':>8} "
            f"{'cpu p95':>8} | "
            f"{'rebuilds':>8} {'rebuild med':>11} {'rebuild p95':>11} {'incr/rebuild':>12} | "
            f"{'authors ms':>10} {'speed-up':>9}")
    print(head)
    print("-" * len(head))
    for _, _, label in BINS:
        s, c, r = s_bins[label], c_bins[label], r_bins[label]
        med = float(np.median(s)) if len(s) else None
        p95 = float(np.percentile(s, 95)) if len(s) else None
        mx = float(np.max(s)) if len(s) else None
        rmed = float(np.median(r)) if len(r) else None
        rp95 = float(np.percentile(r, 95)) if len(r) else None
        ratio = med / rmed if med is not None and rmed else None
        auth = AUTHORS_MS.get(label)
        speed = auth / med if auth and med else None
        cmed = float(np.median(c)) if len(c) else None
        cp95 = float(np.percentile(c, 95)) if len(c) else None
        print(f"{label:>8} {len(s):>6} {fmt(med, width=10)} {fmt(p95)} {fmt(mx)} {fmt(cmed)} {fmt(cp95)} | "
              f"{len(r):>8} {fmt(rmed, width=11)} {fmt(rp95, width=11)} {fmt(ratio, '.3f', 12)} | "
              f"{fmt(auth, '.0f', 10)} {(f'{speed:.0f}x' if speed else '—'):>9}")
    allm = np.array([ms for _, ms, _ in all_steps])
    allc = np.array([c for _, _, c in all_steps])
    print("-" * len(head))
    print(f"{'all':>8} {len(allm):>6} {np.median(allm):>10.2f} {np.percentile(allm, 95):>8.2f} {allm.max():>8.2f} "
          f"{np.median(allc):>8.2f} {np.percentile(allc, 95):>8.2f}")
    print()
    t = s_bins[TARGET_BIN]
    if len(t):
        med = float(np.median(t))
        verdict = "meets" if med <= TARGET_MS else "MISSES"
        print(f"target: median <= {TARGET_MS:.0f} ms at {TARGET_BIN} nodes: {med:.2f} ms, {verdict} the target")
    else:
        print(f"target: no step with {TARGET_BIN} nodes in this run; use more or larger maps")
    print("ms: wall clock (perf_counter); cpu: this thread's CPU time (thread_time), which other")
    print("processes on the machine cannot inflate; a wall p95 far above the cpu p95 means preemption.")
    print("authors ms: the authors' code per decision on the issue's 2-core machine (issue 2).")
    print("rebuild: fresh FrontierMap + InformativeGraph.rebuild_all on the same state "
          "(frontiers + graph only; the step also includes the scan and the arrays).")
    return 0


if __name__ == "__main__":
    sys.exit(main())
