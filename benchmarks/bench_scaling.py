"""How the DRL planner's cost grows with the map: office floors of 1x, 4x and 16x the base area.

For each area scale, one fresh process explores ``office:SEED:area_scale=S`` (130 m x 100 m
at 1x, 260 m x 200 m at 4x, 520 m x 400 m at 16x; corridors scale with the sides) with the
``drl`` planner on the large profile in continuous motion -- the full pipeline of a replanning
step: lidar scans and the incremental frontier + graph update since the last step, the dense
Dijkstra and rarefaction, the policy's inference, the routing. Episodes stop when the floor
is done or after ``--decisions`` replanning steps (default 3000, about 40 minutes of simulated
driving; the larger floors, and the DRL planner on the base one, are only partly explored
then, which the table says).

Printed per scale: floor size, decisions, explored area, dense and sparse graph size at the
end (sparse: median / max over the steps), per-step planning time (median / p95 / max, ms),
the parts (sensing = scans + frontiers + graph update; rarefaction incl. Dijkstra;
inference), and memory: peak RSS of the process (``resource.getrusage(RUSAGE_SELF)
.ru_maxrss``, i.e. everything the OS had resident at the worst moment, including Python,
torch and the model) and its growth over the RSS just before the episode started. A second
table bins the steps of all scales by the area explored when they were taken, which is what
the cost should follow (no faster than linearly), not the size of the unexplored map. The DRL
planner keeps its waypoint until it is reached (see ``DRLPlanner``), so most steps run no
network; the last column is the cost of the steps that did.

    python benchmarks/bench_scaling.py                       # scales 1,4,16, 3000 decisions
    python benchmarks/bench_scaling.py --scales 1,4 --decisions 500

Each scale runs in its own spawned process (so peak RSS is that scale's alone), one after
the other, one torch thread, pinned to one core.
"""

from __future__ import annotations

import os

os.environ["NUMBA_NUM_THREADS"] = "1"
os.environ["OMP_NUM_THREADS"] = "1"
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import multiprocessing as mp  # noqa: E402
import resource  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

AREA_BINS_M2 = (0, 2_000, 5_000, 10_000, 20_000, 40_000, 10**9)


class _Probe:
    """Wraps the DRL planner: per call, the explored area, graph sizes and the step's parts."""

    def __init__(self, planner):
        self.inner = planner
        self.name = planner.name
        self.rows: list[tuple[float, int, int, float, float, float, float]] = []

    def reset(self, sim):
        self.inner.reset(sim)

    def plan(self, sim):
        timing = self.inner.last_timing
        t0 = time.perf_counter()
        w = self.inner.plan(sim)
        total = time.perf_counter() - t0
        ran = self.inner.last_timing is not timing  # False: a kept waypoint, nothing computed
        rarefy_s, infer_s = self.inner.last_timing if ran else (0.0, 0.0)
        sg = self.inner.last_sparse if ran else None
        area = sim.known_reachable * sim.config.resolution ** 2
        # sim.sense_s: scans and graph updates since the last decision (charged to this step).
        self.rows.append((area, sim.graph.n, len(sg) if sg is not None else 0, sim.sense_s,
                          rarefy_s, infer_s, total))
        return w


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def _current_rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def run_scale(scale: float, seed: int, decisions: int, cpu: int | None) -> dict:
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})
    import torch
    torch.set_num_threads(1)
    from deepexplore.config import PROFILES
    from deepexplore.maps import load_map
    from deepexplore.planners import NearestFrontierPlanner, make_planner
    from deepexplore.sim.continuous import ContinuousExplorer
    from deepexplore.sim.episode import run_continuous_episode

    cfg = PROFILES["large"]
    gridmap = load_map(f"office:{seed}:area_scale={scale:g}")
    sim = ContinuousExplorer(gridmap, cfg)
    probe = _Probe(make_planner("drl"))
    rss0 = _current_rss_mb()
    t0 = time.perf_counter()
    # The time cap only has to outlast the decision cap; the floor's own size sets the need.
    res = run_continuous_episode(sim, probe, fallback=NearestFrontierPlanner(), max_time_s=1e9, max_decisions=decisions)
    wall = time.perf_counter() - t0
    free_m2 = sim.num_reachable * cfg.resolution ** 2
    return {
        "scale": scale, "shape": gridmap.shape, "size_m": (gridmap.width * cfg.resolution,
                                                           gridmap.height * cfg.resolution),
        "free_m2": free_m2, "explored_m2": res.explored_m2, "explored": res.explored,
        "done": res.success, "end": res.end_reason, "decisions": res.decisions, "wall_s": wall,
        "dense_n": sim.graph.n, "steps_ms": 1e3 * np.asarray(res.planning_s),
        "probe": np.asarray(probe.rows, dtype=float), "rss_before_mb": rss0, "peak_rss_mb": _rss_mb(),
    }


def _fmt_scale(r: dict) -> str:
    p = r["probe"]
    sparse = p[:, 2][p[:, 2] > 0]
    ran = p[:, 5] > 0
    steps = r["steps_ms"]
    status = "done" if r["done"] else f"partial ({r['end']})"
    return (f"| {r['scale']:g}x | {r['size_m'][0]:.0f} x {r['size_m'][1]:.0f} m | {r['decisions']} | "
            f"{r['explored_m2']:,.0f} m² ({100 * r['explored']:.0f} %, {status}) | {r['dense_n']:,} | "
            f"{np.median(sparse):.0f} / {sparse.max():.0f} | "
            f"{np.median(steps):.1f} / {np.percentile(steps, 95):.1f} / {steps.max():.0f} | "
            f"{1e3 * np.median(p[:, 3]):.1f} | {1e3 * np.median(p[ran, 4]):.1f} | {1e3 * np.median(p[ran, 5]):.1f} | "
            f"{r['peak_rss_mb']:.0f} (+{r['peak_rss_mb'] - r['rss_before_mb']:.0f}) |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scales", default="1,4,16", help="area multiples of the 130 m x 100 m floor")
    ap.add_argument("--seed", type=int, default=200, help="office seed (not one of the benchmark's)")
    ap.add_argument("--decisions", type=int, default=3000, help="replanning steps at most per floor")
    args = ap.parse_args()
    scales = [float(s) for s in args.scales.split(",")]
    cpu = min(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None
    ctx = mp.get_context("spawn")
    results = []
    for s in scales:
        with ctx.Pool(1) as pool:
            r = pool.apply(run_scale, (s, args.seed, args.decisions, cpu))
        results.append(r)
        print(f"scale {s:g}: {r['decisions']} decisions in {r['wall_s']:.0f} s wall", flush=True)

    print()
    print("| area | floor | decisions | explored at the end | dense nodes | sparse nodes (median / max) | "
          "step ms (median / p95 / max) | sensing ms | rarefaction ms | inference ms | peak RSS MB (growth) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(_fmt_scale(r))

    # Cost against the explored area, all scales pooled: planning time per step should follow
    # the explored area (graph size), at most linearly.
    print()
    print("| explored area (m²) | steps | dense nodes (median) | step ms: sensing + planner (median / p95) | "
          "rarefaction + inference ms where the policy ran (median / p95) |")
    print("|---|---|---|---|---|")
    p = np.concatenate([r["probe"] for r in results])
    for lo, hi in zip(AREA_BINS_M2[:-1], AREA_BINS_M2[1:], strict=True):
        sel = (p[:, 0] >= lo) & (p[:, 0] < hi)
        if sel.sum() < 10:
            continue
        step = 1e3 * (p[sel, 3] + p[sel, 6])
        label = f"{lo:,}-{hi:,}" if hi < 10**9 else f">= {lo:,}"
        ran = sel & (p[:, 5] > 0)
        policy = 1e3 * (p[ran, 4] + p[ran, 5])
        print(f"| {label} | {int(sel.sum())} | {np.median(p[sel, 1]):,.0f} | "
              f"{np.median(step):.1f} / {np.percentile(step, 95):.1f} | "
              f"{np.median(policy):.1f} / {np.percentile(policy, 95):.1f} |")


if __name__ == "__main__":
    main()
