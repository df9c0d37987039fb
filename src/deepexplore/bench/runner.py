"""Benchmark harness: every planner on the same maps, in parallel, with a summary table.

Two kinds of episode, as the profile runs them (``SimConfig.motion``, overridable):
``discrete`` (decide on arrival at a neighbour node; Table I's path length and decision
time) and ``continuous`` (drive while replanning every ``replan_period_s``; Table II's
distance, makespan, per-step planning time and m^2 explored per metre and per second).
Records of both kinds are flat dicts; per-step planning times and trajectories ride along
as lists for the summary and the trajectory figure (CSV has neither, JSON the planning times).
"""

from __future__ import annotations

import csv
import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from deepexplore.config import SMALL, SimConfig, check_motion
from deepexplore.maps import load_map
from deepexplore.planners import make_planner
from deepexplore.runtime import configure_allocator
from deepexplore.sim.episode import make_explorer, play_episode
from deepexplore.sim.explorer import check_profile_fits

# Record keys holding per-step lists: left out of CSV; JSON leaves out the trajectories (tens
# of thousands of points) and, unless asked for (``per_step``), the per-step planning times
# (~40 KB per large-profile run; the records keep their median and p95).
LIST_KEYS = ("planning_ms", "trajectory")
JSON_DROPPED = ("trajectory",)


@dataclass(frozen=True)
class Job:
    map_spec: str
    planners: tuple[str, ...]
    config: SimConfig
    planner_kwargs: tuple  # ((name, {kwargs}), ...) kept hashable-free but picklable
    max_steps: int | None
    motion: str = "discrete"
    keep_trajectory: bool = False


def _init_worker() -> None:
    # One core per worker: planning-time figures are per-core, and workers must not fight.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    configure_allocator()
    torch.set_num_threads(1)


def _run_job(job: Job) -> list[dict]:
    gridmap = load_map(job.map_spec)
    kwargs = dict(job.planner_kwargs)
    out = []
    sim = make_explorer(gridmap, job.config, job.motion)
    for name in job.planners:  # play_episode resets the simulator for each
        result = play_episode(sim, make_planner(name, **kwargs.get(name, {})), fallback=make_planner("nearest"),
                              max_steps=job.max_steps)
        rec = result.record()
        rec["map"], rec["planner"] = job.map_spec, name  # the spec as asked, settings included
        if result.continuous:
            rec["planning_ms"] = [round(1e3 * t, 3) for t in result.planning_s]
        if job.keep_trajectory:
            rec["trajectory"] = result.trajectory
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
    motion: str | None = None,
    trajectories: int = 0,
) -> list[dict]:
    """Run every planner on every map; one record per (map, planner), in map order.

    ``motion``: ``"discrete"`` or ``"continuous"`` (default: the profile's ``motion``).
    ``trajectories``: keep the robot's path (``record["trajectory"]``) on the first this many maps.
    """
    motion = config.motion if motion is None else check_motion(motion)  # before spawning anything
    for name in planners:  # fail fast on a typo, before spawning anything
        make_planner(name, **(planner_kwargs or {}).get(name, {}))
    if map_specs:  # and on a map the profile cannot run (e.g. a Dungeon PNG with --profile large)
        check_profile_fits(load_map(map_specs[0]), config)
    jobs = [Job(spec, tuple(planners), config, tuple((planner_kwargs or {}).items()), max_steps, motion,
                i < trajectories)
            for i, spec in enumerate(map_specs)]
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


def _paired_gain(rs: list[dict], base: dict[str, dict], key: str) -> float | None:
    """Mean of ``key`` over ``rs`` relative to the baseline's, on maps where both succeeded.

    Paired so that one failure (which runs to the cap) does not flatter anybody.
    """
    pairs = [(r[key], base[r["map"]][key]) for r in rs
             if r["map"] in base and r["success"] and base[r["map"]]["success"]]
    if not pairs:
        return None
    a, b = np.array(pairs, dtype=float).T
    return float(a.mean() / b.mean() - 1.0)


def is_continuous(records: list[dict]) -> bool:
    """Whether the records come from continuous-motion episodes (they carry a makespan)."""
    return bool(records) and "makespan_s" in records[0]


def summarize(records: list[dict], baseline: str | None = "nearest") -> list[dict]:
    """Per-planner summary rows, in first-seen planner order.

    Discrete records: mean ± std path length, success rate, steps, planning ms, setup time.
    Continuous records (Table II): mean ± std over episodes of distance (m), makespan (s),
    m^2/m and m^2/s; per-step planning time pooled over every step of every episode (mean,
    std, median, p95, in ms); guard firings per episode (the simulator's oscillation guard
    plus the planner's own loop guard, e.g. drl's). ``vs_<baseline>``: paired gain in
    distance (and, continuous, in makespan) against the baseline planner.
    """
    planners = list(dict.fromkeys(r["planner"] for r in records))
    by = {p: [r for r in records if r["planner"] == p] for p in planners}
    base = {r["map"]: r for r in by.get(baseline, [])} if baseline else {}
    continuous = is_continuous(records)
    rows = []
    for p in planners:
        rs = by[p]
        row: dict = {"planner": p, "episodes": len(rs), "success": float(np.mean([r["success"] for r in rs])),
                     "explored_mean": float(np.mean([r["explored"] for r in rs]))}
        if continuous:
            for key in ("distance_m", "makespan_s", "m2_per_m", "m2_per_s"):
                v = np.array([r[key] for r in rs], dtype=float)
                row[key + "_mean"], row[key + "_std"] = float(v.mean()), float(v.std())
            steps = np.concatenate([np.asarray(r["planning_ms"], dtype=float) for r in rs])
            row.update(planning_ms_mean=float(steps.mean()), planning_ms_std=float(steps.std()),
                       planning_ms_median=float(np.median(steps)),
                       planning_ms_p95=float(np.percentile(steps, 95)), steps=int(steps.size),
                       guard_fired_mean=float(np.mean([r["guard_fired"] + r.get("planner_guard_fired", 0)
                                                        for r in rs])))
            gains = {"": "distance_m", "_makespan": "makespan_s"}
        else:
            d = np.array([r["distance"] for r in rs])
            row.update(distance_mean=float(d.mean()), distance_std=float(d.std()),
                       steps_mean=float(np.mean([r["steps"] for r in rs])),
                       planning_ms_median=float(np.median([r["planning_ms_median"] for r in rs])),
                       setup_ms_mean=float(np.mean([r.get("setup_ms", 0.0) for r in rs])))
            gains = {"": "distance"}
        if base and p != baseline:
            for suffix, key in gains.items():
                g = _paired_gain(rs, base, key)
                if g is not None:
                    row[f"vs_{baseline}{suffix}"] = g
        rows.append(row)
    return rows


def _name_width(rows: list[dict], minimum: int) -> int:
    """Width of the planner column: planner specs with settings can be long."""
    return max([minimum] + [len(r["planner"]) for r in rows])


def format_table(rows: list[dict], baseline: str | None = "nearest") -> str:
    """The summary as a text table (Table I columns, or Table II's for continuous rows)."""
    if rows and "makespan_s_mean" in rows[0]:
        return _format_continuous(rows, baseline)
    key = "vs_" + (baseline or "")
    pw = _name_width(rows, 10)
    head = f"{'planner':<{pw}} {'episodes':>8} {'success':>8} {'distance (mean ± std)':>24} {'steps':>7} " \
           f"{'explored':>9} {'plan ms':>8} {'setup s':>8} {'vs ' + (baseline or '-'):>12}"
    lines = [head, "-" * len(head)]
    for r in rows:
        vs = f"{100 * r[key]:+.1f} %" if key in r else "—"
        lines.append(
            f"{r['planner']:<{pw}} {r['episodes']:>8} {100 * r['success']:>7.1f}% "
            f"{r['distance_mean']:>13.1f} ± {r['distance_std']:<8.1f} {r['steps_mean']:>7.1f} "
            f"{100 * r['explored_mean']:>8.2f}% {r['planning_ms_median']:>8.2f} "
            f"{r['setup_ms_mean'] / 1e3:>8.2f} {vs:>12}")
    return "\n".join(lines)


def _format_continuous(rows: list[dict], baseline: str | None) -> str:
    def pm(r, key, fmt):
        return f"{format(r[key + '_mean'], fmt)} ± {format(r[key + '_std'], fmt)}"

    key = "vs_" + (baseline or "")
    cols = [("planner", _name_width(rows, 12)), ("success", 8), ("distance m", 17), ("makespan s", 17),
            ("plan s/step", 15), ("median ms", 9), ("p95 ms", 8), ("m²/m", 12), ("m²/s", 12), ("guard", 6),
            ("dist vs " + (baseline or "-"), 16)]
    head = " ".join(f"{c:<{w}}" if i == 0 else f"{c:>{w}}" for i, (c, w) in enumerate(cols))
    lines = [head, "-" * len(head)]
    for r in rows:
        plan = f"{r['planning_ms_mean'] / 1e3:.3f} ± {r['planning_ms_std'] / 1e3:.3f}"
        vs = f"{100 * r[key]:+.1f} %" if key in r else "—"
        cells = [r["planner"], f"{100 * r['success']:.0f} %", pm(r, "distance_m", ".0f"),
                 pm(r, "makespan_s", ".0f"), plan, f"{r['planning_ms_median']:.1f}",
                 f"{r['planning_ms_p95']:.1f}", pm(r, "m2_per_m", ".2f"), pm(r, "m2_per_s", ".2f"),
                 f"{r['guard_fired_mean']:.1f}", vs]
        lines.append(" ".join(f"{c:<{w}}" if i == 0 else f"{c:>{w}}"
                              for i, (c, (_, w)) in enumerate(zip(cells, cols, strict=True))))
    return "\n".join(lines)


def _without(records: list[dict], keys: tuple[str, ...]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in keys} for r in records]


def write_csv(records: list[dict], path: str | Path) -> None:
    """Per-episode records, one row each, columns in first-seen order (lists left out)."""
    flat = _without(records, LIST_KEYS)
    keys = list(dict.fromkeys(k for r in flat for k in r))
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(flat)


def write_json(records: list[dict], rows: list[dict], path: str | Path, per_step: bool = False) -> None:
    """Summary rows and per-episode records; ``per_step`` keeps every step's planning time
    (needed to pool the per-step statistics of several files later)."""
    dropped = JSON_DROPPED if per_step else LIST_KEYS
    Path(path).write_text(json.dumps({"summary": rows, "episodes": _without(records, dropped)}, indent=1))


def plot(records: list[dict], path: str | Path, title: str = "") -> None:
    """Box plot of path length per planner, with the mean marked (like the paper's Fig. 6)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    planners = list(dict.fromkeys(r["planner"] for r in records))
    key, unit = ("distance_m", "m") if is_continuous(records) else ("distance", "cells")
    data = [[r[key] for r in records if r["planner"] == p and r["success"]] for p in planners]
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(planners), 4))
    ax.boxplot(data, showmeans=True, widths=0.6)
    ax.set_xticks(range(1, len(planners) + 1), planners)
    ax.set_ylabel(f"path length ({unit}), successful episodes")
    ax.set_title(title or f"{len(records) // max(1, len(planners))} maps")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
