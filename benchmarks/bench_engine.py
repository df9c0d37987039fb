"""Cost of one planning call of the belief-only engine on a 0.05 m, 60 m x 60 m grid.

    python benchmarks/bench_engine.py [--calls 40] [--seed 1] [--planners nearest,drl]

A simulated robot (``deepexplore.online.SimRobot``) explores a generated 60 m x 60 m office
(``office:SEED:width_m=60,height_m=60``, at 0.05 m: 1203 x 1205 cells, walls offset from the
planning cells) with a 10 m lidar; after each scan the whole grid goes to
``ExplorationEngine.update`` as an OccupancyGrid, and the call is timed: conservative
resampling to the planning cell (chosen from the map and the 0.2 m robot: 0.1 m here) +
inflation, the graph update (incremental in the changed box, or a
rebuild where SLAM flipped a free cell) and the decision (reachability, frontier targets,
the planner, the path). The first two calls (start-up, numba and torch warm-up) are not
counted. Baseline in the same run, on the same states: the planner's decision alone
(``nearest``: ``plan``; ``drl``: ``decide``, i.e. rarefaction + observation + the network).
The "SLAM noise" row flips 0.05 % of the known cells of each published grid free <-> occupied,
as SLAM does, which sends every call down the rebuild path: the worst case. Each planner also
runs on 0.4 m planning cells (the cell before it was chosen from the map) in the same run, as
the baseline of the ratio. Bars: <= 30 ms (nearest) and <= 50 ms (drl), median.
"""

from __future__ import annotations

import os

os.environ["NUMBA_NUM_THREADS"] = "1"
os.environ["OMP_NUM_THREADS"] = "1"

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench_sim import cpu_name  # noqa: E402  (benchmarks/ is on the path of its scripts)
from deepexplore.maps import load_map  # noqa: E402
from deepexplore.online import EngineConfig, ExplorationEngine, SimRobot  # noqa: E402

BARS_MS = {"nearest": 30.0, "drl": 50.0}
WARMUP = 2


def planner_alone(engine: ExplorationEngine) -> float:
    """Seconds of the planner's own decision on the engine's current state."""
    planner, state = engine.planner, engine.state
    state.graph._paths = None  # the engine's call left its shortest paths cached: time them again
    t0 = time.perf_counter()
    if hasattr(planner, "decide"):
        planner.decide(state)
    else:
        planner.plan(state)
    return time.perf_counter() - t0


def run(planner: str, spec: str, calls: int, slam: bool, cell: float | None = None) -> dict:
    robot = SimRobot(load_map(spec), upsample=8, pad=(3, 5), sensor_range_m=10.0)
    engine = ExplorationEngine(EngineConfig(planner=planner, robot_radius=0.2, planning_cell=cell))
    rows, alone, kinds = [], [], {}
    step = 0
    for step in range(calls + WARMUP):
        robot.scan()
        grid = robot.grid(slam=slam, crop=False)
        plan = engine.update(grid, robot.pose, stamp=float(step))
        if step >= WARMUP:
            rows.append((plan.total_s, plan.resample_s, plan.update_s, plan.decide_s))
            kinds[plan.graph_update] = kinds.get(plan.graph_update, 0) + 1
            alone.append(planner_alone(engine))
        if plan.status != "exploring":
            break
        robot.move_to(plan.waypoint)
    a = 1e3 * np.asarray(rows)
    return {"grid": grid.data.shape, "calls": len(rows), "median": np.median(a, axis=0),
            "p95": np.percentile(a[:, 0], 95), "alone": 1e3 * float(np.median(alone)), "kinds": kinds,
            "cell": engine.frame.resolution}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--calls", type=int, default=40, help="timed calls per row")
    p.add_argument("--seed", type=int, default=1, help="office seed")
    p.add_argument("--planners", default="nearest,drl")
    args = p.parse_args()
    torch.set_num_threads(1)
    spec = f"office:{args.seed}:width_m=60,height_m=60"
    names = args.planners.split(",")
    cases = [(name, False, None) for name in names] + [("nearest", True, None)] + [(n, False, 0.4) for n in names]
    results = [(name, slam, cell, run(name, spec, args.calls, slam, cell)) for name, slam, cell in cases]
    shape = results[0][3]["grid"]
    print(f"CPU: {cpu_name()} ({os.cpu_count()} logical CPUs visible), one thread; map {spec} at 0.05 m "
          f"({shape[1]} x {shape[0]} cells), planning cell chosen: {results[0][3]['cell']:g} m")
    head = (f"{'planner':<26} {'calls':>5} {'call ms':>8} {'p95':>7} {'resample':>8} {'graph':>7} {'decision':>8} "
            f"{'planner alone':>13} {'bar':>5}  {'vs 0.4 m':>8}  graph updates")
    print(head)
    print("-" * len(head))
    base = {name: r["median"][0] for name, slam, cell, r in results if cell == 0.4}
    for name, slam, cell, r in results:
        med = r["median"]
        bar = BARS_MS.get(name) if cell is None and not slam else None
        verdict = "" if bar is None else ("ok" if med[0] <= bar else "OVER")
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(r["kinds"].items()))
        label = name + (" (SLAM noise)" if slam else "") + (f" ({cell:g} m cells)" if cell else "")
        ratio = f"{med[0] / base[name]:.2f}x" if cell is None and not slam and name in base else ""
        print(f"{label:<26} {r['calls']:>5} {med[0]:>8.1f} {r['p95']:>7.1f} {med[1]:>8.1f} {med[2]:>7.1f} "
              f"{med[3]:>8.1f} {r['alone']:>13.1f} {'' if bar is None else f'{bar:g}':>5} {verdict:<4} "
              f"{ratio:>8}  {kinds}")
    print("columns: medians in ms of the engine call and its parts; 'planner alone' is the baseline: the planner's "
          "own decision (nearest: plan, drl: decide) on the same states")


if __name__ == "__main__":
    main()
