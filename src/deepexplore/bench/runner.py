"""Benchmark harness: every planner on the same maps, in parallel, with a summary table."""

from __future__ import annotations

import csv
import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from deepexplore.config import SMALL, SimConfig
from deepexplore.planners import EpisodeResult, make_planner, run_episode
from deepexplore.sim.explorer import Explorer


@dataclass(frozen=True)
class Job:
    map_spec: str
    planners: tuple[str, ...]
    config: SimConfig
    planner_kwargs: tuple  # ((name, {kwargs}), ...) kept hashable-free but picklable
    max_steps: int | None


def _init_worker() -> None:
    # One core per worker: planning-time figures are per-core, and workers must not fight.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency, but the harness does not need it
        pass


def _run_job(job: Job) -> list[dict]:
    from deepexplore.maps import load_map
    gridmap = load_map(job.map_spec)
    sim = Explorer(gridmap, job.config)
    kwargs = dict(job.planner_kwargs)
    out = []
    for name in job.planners:
        result = run_episode(sim, make_planner(name, **kwargs.get(name, {})), job.max_steps)
        rec = result.record()
        rec["map"] = job.map_spec
        rec["planning_ms_p95"] = round(result.planning_ms_p95, 4)
        rec["setup_ms"] = round(result.setup_ms, 2)
        rec["end_reason"] = result.end_reason
        out.append(rec)
    return out


def run_benchmark(
    planners: list[str],
    map_specs: list[str],
    workers: int = 1,
    config: SimConfig = SMALL,
    planner_kwargs: dict[str, dict] | None = None,
    max_steps: int | None = None,
    progress: bool = True,
) -> list[dict]:
    """Run every planner on every map; one record per (map, planner), in map order."""
    for name in planners:  # fail fast on a typo, before spawning anything
        make_planner(name, **(planner_kwargs or {}).get(name, {}))
    jobs = [Job(spec, tuple(planners), config, tuple((planner_kwargs or {}).items()), max_steps)
            for spec in map_specs]
    bar = tqdm(total=len(jobs) * len(planners), desc="benchmark", unit="episode", disable=not progress,
               dynamic_ncols=True)
    results: list[list[dict]] = []
    if workers <= 1:
        _init_worker()
        for job in jobs:
            results.append(_run_job(job))
            bar.update(len(planners))
    else:
        with ProcessPoolExecutor(max_workers=workers, initializer=_init_worker) as pool:
            for recs in pool.map(_run_job, jobs):
                results.append(recs)
                bar.update(len(planners))
    bar.close()
    return [r for recs in results for r in recs]


def summarize(records: list[dict], baseline: str | None = "nearest") -> list[dict]:
    """Per-planner mean ± std distance, success rate, steps, planning ms, and gain vs baseline."""
    planners = list(dict.fromkeys(r["planner"] for r in records))
    by = {p: [r for r in records if r["planner"] == p] for p in planners}
    base = {r["map"]: r for r in by.get(baseline, [])} if baseline else {}
    rows = []
    for p in planners:
        rs = by[p]
        d = np.array([r["distance"] for r in rs])
        row = {
            "planner": p,
            "episodes": len(rs),
            "success": float(np.mean([r["success"] for r in rs])),
            "distance_mean": float(d.mean()),
            "distance_std": float(d.std()),
            "steps_mean": float(np.mean([r["steps"] for r in rs])),
            "explored_mean": float(np.mean([r["explored"] for r in rs])),
            "planning_ms_median": float(np.median([r["planning_ms_median"] for r in rs])),
            "setup_ms_mean": float(np.mean([r.get("setup_ms", 0.0) for r in rs])),
        }
        if base and p != baseline:
            # Paired on maps that both finished, so one failure does not flatter anybody.
            pairs = [(r["distance"], base[r["map"]]["distance"]) for r in rs
                     if r["map"] in base and r["success"] and base[r["map"]]["success"]]
            if pairs:
                a, b = np.array(pairs).T
                row["vs_" + baseline] = float(a.mean() / b.mean() - 1.0)
        rows.append(row)
    return rows


def format_table(rows: list[dict], baseline: str | None = "nearest") -> str:
    key = "vs_" + (baseline or "")
    head = f"{'planner':<10} {'episodes':>8} {'success':>8} {'distance (mean ± std)':>24} {'steps':>7} " \
           f"{'explored':>9} {'plan ms':>8} {'setup s':>8} {'vs ' + (baseline or '-'):>12}"
    lines = [head, "-" * len(head)]
    for r in rows:
        vs = f"{100 * r[key]:+.1f} %" if key in r else "—"
        lines.append(
            f"{r['planner']:<10} {r['episodes']:>8} {100 * r['success']:>7.1f}% "
            f"{r['distance_mean']:>13.1f} ± {r['distance_std']:<8.1f} {r['steps_mean']:>7.1f} "
            f"{100 * r['explored_mean']:>8.2f}% {r['planning_ms_median']:>8.2f} "
            f"{r['setup_ms_mean'] / 1e3:>8.2f} {vs:>12}")
    return "\n".join(lines)


def write_csv(records: list[dict], path: str | Path) -> None:
    keys = ["map", "planner", "distance", "steps", "explored", "success", "planning_ms_median"]
    extra = [k for k in records[0] if k not in keys] if records else []
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys + extra)
        w.writeheader()
        w.writerows(records)


def write_json(records: list[dict], rows: list[dict], path: str | Path) -> None:
    Path(path).write_text(json.dumps({"summary": rows, "episodes": records}, indent=1))


def plot(records: list[dict], path: str | Path, title: str = "") -> None:
    """Box plot of path length per planner, with the mean marked (like the paper's Fig. 6)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    planners = list(dict.fromkeys(r["planner"] for r in records))
    data = [[r["distance"] for r in records if r["planner"] == p and r["success"]] for p in planners]
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(planners), 4))
    ax.boxplot(data, showmeans=True, widths=0.6)
    ax.set_xticks(range(1, len(planners) + 1), planners)
    ax.set_ylabel("path length (cells), successful episodes")
    ax.set_title(title or f"{len(records) // max(1, len(planners))} maps")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
