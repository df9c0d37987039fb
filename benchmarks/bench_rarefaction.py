"""Cost and size of graph rarefaction (Alg. 1) along nearest-frontier episodes on larger maps.

At every decision step of a nearest-frontier episode the dense informative graph is rarefied
(``deepexplore.graph.rarefaction.rarefy``) from the robot's node; the script prints the dense
and sparse node counts and the time of one rarefaction (median, p95, max; wall clock, plus
the thread's CPU time in the summary, which a busy machine does not inflate), split into the
dense Dijkstra (``graph.shortest_paths``, which a planner usually has already) and the rest.

    python benchmarks/bench_rarefaction.py                          # 3 Dungeons of 1280 x 960
    python benchmarks/bench_rarefaction.py --profile large --maps office:0 office:1 office:2

Default maps: ``generated:SEED:width=1280,height=960`` (4x the paper's small maps) with the
small profile's sensor and a node every 8 cells, k = 8 (about 2.7k dense nodes at the end),
sparse radius 48 cells (0.6 x the sensor range, as the paper's 12 m for 20 m), k_sparse 10.
With ``--profile`` the profile's own lattice, ``sparse_radius`` and ``k_sparse`` are used.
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
import time  # noqa: E402

import numpy as np  # noqa: E402

from deepexplore.config import PROFILES, SMALL  # noqa: E402
from deepexplore.graph.rarefaction import rarefy  # noqa: E402
from deepexplore.maps import load_map  # noqa: E402
from deepexplore.planners import NearestFrontierPlanner  # noqa: E402
from deepexplore.sim import Explorer  # noqa: E402

DEFAULT_MAPS = [f"generated:{s}:width=1280,height=960" for s in (0, 1, 2)]
BINS = [(0, 999, "<1000"), (1000, 1999, "1000-1999"), (2000, 2999, "2000-2999"), (3000, 10**9, ">=3000")]


def pin_one_core() -> str:
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned"
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return f"pinned to CPU {cpu}"


def run_map(spec: str, cfg, radius: float, k_sparse: int, every: int, max_steps: int,
            keep_covered: bool, chain_edges: str) -> list[tuple]:
    """(dense n, sparse n, dijkstra ms, rarefy ms, width, rarefy CPU ms) at every ``every``-th step."""
    sim = Explorer(load_map(spec), cfg)
    planner = NearestFrontierPlanner()
    planner.reset(sim)
    rows = []
    while not sim.done and sim.steps < max_steps:
        if sim.steps % every == 0:
            g = sim.graph
            gc.disable()
            t0 = time.perf_counter()
            paths = g.shortest_paths(sim.current)
            t1 = time.perf_counter()
            c1 = time.thread_time()
            sg = rarefy(g, sim.belief, sim.current, radius, k_sparse, paths=paths,
                        keep_covered=keep_covered, chain_edges=chain_edges)
            c2 = time.thread_time()
            t2 = time.perf_counter()
            gc.enable()
            rows.append((g.n, len(sg), (t1 - t0) * 1e3, (t2 - t1) * 1e3, sg.width, (c2 - c1) * 1e3))
        target = planner.plan(sim)
        if target is None:
            break
        sim.move_to(int(target))
    return rows


def stats(v) -> str:
    v = np.asarray(v, dtype=float)
    return f"{np.median(v):6.2f} {np.percentile(v, 95):6.2f} {v.max():6.2f}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--maps", nargs="+", default=DEFAULT_MAPS, help="map specs")
    ap.add_argument("--profile", choices=sorted(PROFILES), default=None,
                    help="simulator profile (default: small sensor, node_spacing 8, k 8)")
    ap.add_argument("--radius", type=float, default=None, help="sparse radius D_th in cells")
    ap.add_argument("--k-sparse", type=int, default=None)
    ap.add_argument("--every", type=int, default=1, help="rarefy every n-th step")
    ap.add_argument("--max-steps", type=int, default=3000)
    ap.add_argument("--drop-covered", action="store_true", help="keep_covered=False")
    ap.add_argument("--chain-edges", choices=("all", "needed"), default="all")
    args = ap.parse_args(argv)

    if args.profile is None:
        cfg = SMALL.with_(node_spacing=8, k_neighbors=8)
        radius, k_sparse = 48.0, 10
    else:
        cfg = PROFILES[args.profile]
        radius = float(getattr(cfg, "sparse_radius", 0.6 * cfg.sensor_range))
        k_sparse = int(getattr(cfg, "k_sparse", 10))
    radius = args.radius if args.radius is not None else radius
    k_sparse = args.k_sparse if args.k_sparse is not None else k_sparse
    print(f"rarefaction benchmark, {pin_one_core()}; radius {radius:g} cells, k_sparse {k_sparse}, "
          f"keep_covered={not args.drop_covered}, chain_edges={args.chain_edges}; "
          f"dense lattice {cfg.node_spacing or cfg.node_grid}, k {cfg.k_neighbors}")
    # Compile the kernels outside the timings.
    run_map(args.maps[0], cfg, radius, k_sparse, 10**9, 1, not args.drop_covered, args.chain_edges)

    everything = []
    print("\n(sparse@max: sparse nodes when the dense graph is largest; sparse max: largest sparse "
          "graph, with its dense size; width: most neighbour columns)")
    print(f"{'map':38s} {'steps':>5s} {'dense max':>9s} {'sparse@max':>10s} {'sparse max':>15s} "
          f"{'width':>5s} | {'rarefy ms med p95 max':>21s} | {'dijkstra ms med p95 max':>23s}")
    for spec in args.maps:
        rows = run_map(spec, cfg, radius, k_sparse, args.every, args.max_steps,
                       not args.drop_covered, args.chain_edges)
        everything += rows
        a = np.array(rows, dtype=float)
        at, top = int(np.argmax(a[:, 0])), int(np.argmax(a[:, 1]))
        big = f"{int(a[top, 1])} of {int(a[top, 0])}"
        print(f"{spec:38s} {len(rows):5d} {int(a[at, 0]):9d} {int(a[at, 1]):10d} {big:>15s} "
              f"{int(a[:, 4].max()):5d} | {stats(a[:, 3]):>21s} | {stats(a[:, 2]):>23s}")

    a = np.array(everything, dtype=float)
    print(f"\nby dense graph size (all maps): {'bin':>10s} {'states':>6s} {'sparse med':>10s} "
          f"{'ratio med':>9s} | {'rarefy ms med p95 max':>21s} | {'+dijkstra ms med p95 max':>24s}")
    for lo, hi, label in BINS:
        sel = (a[:, 0] >= lo) & (a[:, 0] <= hi)
        if not sel.any():
            continue
        b = a[sel]
        print(f"{'':31s} {label:>10s} {int(sel.sum()):6d} {np.median(b[:, 1]):10.0f} "
              f"{np.median(b[:, 1] / b[:, 0]):9.1%} | {stats(b[:, 3]):>21s} | {stats(b[:, 2] + b[:, 3]):>24s}")
    print(f"\nall states: {len(a)}; rarefy wall ms median {np.median(a[:, 3]):.2f}, p95 "
          f"{np.percentile(a[:, 3], 95):.2f} (CPU ms median {np.median(a[:, 5]):.2f}, p95 "
          f"{np.percentile(a[:, 5], 95):.2f}, max {a[:, 5].max():.2f}); with Dijkstra wall median "
          f"{np.median(a[:, 2] + a[:, 3]):.2f}, p95 {np.percentile(a[:, 2] + a[:, 3], 95):.2f}")


if __name__ == "__main__":
    main()
