"""Benchmark harness: every planner on the same maps, in parallel, with a summary table.

Two kinds of episode, as the profile runs them (``SimConfig.motion``, overridable):
``discrete`` (decide on arrival at a neighbour node; Table I's path length and decision
time) and ``continuous`` (drive while replanning every ``replan_period_s``; Table II's
distance, makespan, per-step planning time and m^2 explored per metre and per second).
Records of both kinds are flat dicts; per-step planning times, trajectories and coverage
curves ride along as lists for the summary and the figures (CSV has none of them, JSON, where asked, the
planning times and the coverage curves).

Nothing computed is lost: every input is checked before the first episode, each (map,
planner) episode is a job of its own whose record goes to the record log
(:mod:`deepexplore.bench.records`) the moment it finishes, a map that fails gives an error
record instead of ending the run, and an interrupt stops the workers at once. Final files
are written atomically (:mod:`deepexplore.outputs`).
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

from deepexplore.bench.jobs import (  # noqa: F401  (trajectory_on_map: the harness's API)
    Job,
    error_record,
    trajectory_on_map,
)
from deepexplore.bench.jobs import init_worker as _init_worker
from deepexplore.bench.jobs import run_job as _run_job  # looked up here at each call (tests replace it)
from deepexplore.bench.records import RecordLog, is_error
from deepexplore.config import ENGINE_MOTION, SMALL, SimConfig, check_motion, default_motion
from deepexplore.maps import load_map
from deepexplore.online.engine_config import privileged
from deepexplore.outputs import atomic_output, write_text_atomic
from deepexplore.planners import check_planner_motion, make_planner
from deepexplore.signals import worker_signals
from deepexplore.sim.explorer import check_profile_fits

# Record keys holding per-step lists: left out of CSV; JSON leaves out the trajectories (tens
# of thousands of points) and, unless asked for (``per_step``), the per-step planning times
# (~40 KB per large-profile run; the records keep their median and p95) and the coverage
# curves (up to ~200 points an episode, see CoverageCurve).
LIST_KEYS = ("planning_ms", "trajectory", "coverage")
#: ``motion`` of episodes played through the robot engine (``benchmark --motion engine``).
ENGINE = ENGINE_MOTION
JSON_DROPPED = ("trajectory",)
#: The most episodes (maps x planners) one benchmark runs: 100,000 is weeks of CPU time on the
#: large profile; more is a typo (--n 1000000000 built every spec first, 7.2 GB). Split larger
#: studies with --offset into runs of their own.
MAX_EPISODES = 100_000
#: The most map names a benchmark lists (--n plus --offset): the names are built before the slice.
MAX_MAP_LIST = 1_000_000


def check_episode_count(maps: int, planners: int, offset: int = 0) -> None:
    """Refuse a benchmark of more than MAX_EPISODES episodes, or a map list longer than
    MAX_MAP_LIST, from the counts, before anything is built; the message names the limit."""
    if maps * max(1, planners) > MAX_EPISODES:
        raise ValueError(f"--n {maps:,} maps x {planners} planner(s) is {maps * max(1, planners):,} episodes, more "
                         f"than MAX_EPISODES = {MAX_EPISODES:,}; split the run into slices with --offset")
    if maps + offset > MAX_MAP_LIST:
        raise ValueError(f"--offset {offset:,} + --n {maps:,} lists {maps + offset:,} maps, more than MAX_MAP_LIST = "
                         f"{MAX_MAP_LIST:,}; name a seed range instead, e.g. --maps generated:A-B")


def _init_pool_worker(main_pid: int) -> None:
    """A worker process of the local pool: the main process alone handles interrupts, and stops
    the workers (:func:`deepexplore.signals.worker_signals`); then one core per worker."""
    worker_signals(main_pid)
    _init_worker()


def worker_count(workers: int, jobs: int) -> int:
    """Workers actually started: never more than there are episodes to run, at least 1."""
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a whole number >= 1, got {workers!r}")
    return max(1, min(workers, jobs))


def _check_run(planners: list[str], map_specs: list[str], planner_kwargs: dict[str, dict], workers: int) -> None:
    """Refuse, before any episode, what would fail later or give a misleading table."""
    worker_count(workers, 1)
    if not planners:
        raise ValueError("no planner given; name at least one, e.g. --planners nearest,utility")
    for label, items in (("planner", planners), ("map", map_specs)):
        twice = sorted({x for x in items if items.count(x) > 1})
        if twice:
            raise ValueError(f"{label} {', '.join(map(repr, twice))} is listed more than once; list each once")
    for name in planners:  # a typo or a bad setting, e.g. utility:potential_scale=abc
        make_planner(name, **planner_kwargs.get(name, {}))


def _episodes(jobs: list[Job], workers: int, address: str | None = None) -> Iterator[dict]:
    """Each job's record as it finishes: in order in this process, as completed in workers, or
    as completed in Ray tasks on the cluster at ``address`` (:mod:`deepexplore.bench.cluster`).

    On any exit other than running to the end (an interrupt, the caller stopping early, a
    worker dying) the workers are terminated at once (on a cluster: its tasks cancelled):
    nothing waits for their episodes.
    """
    if address is not None:
        from deepexplore.bench.cluster import ray_episodes
        yield from ray_episodes(jobs, address)
        return
    if workers <= 1:
        _init_worker()
        for job in jobs:
            yield _run_job(job)
        return
    pool = ProcessPoolExecutor(max_workers=workers, initializer=_init_pool_worker, initargs=(os.getpid(),))
    finished = False
    try:
        futures = [pool.submit(_run_job, job) for job in jobs]
        for future in as_completed(futures):
            yield future.result()
        finished = True
    finally:
        if finished:
            pool.shutdown()
        else:
            _terminate(pool)


def _terminate(pool: ProcessPoolExecutor) -> None:
    """Stop a pool now: cancel queued jobs and end the running ones' processes."""
    # The executor has no public way to stop running calls before Python 3.14 (terminate_workers),
    # so its process table is read directly; shutdown() below drops it.
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in processes:
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + 3.0
    for p in processes:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():  # SIGTERM is not ignored in workers, but a process stuck in the kernel may linger
            p.kill()
            p.join(1.0)
    # Let the executor's manager thread see its dead workers and close its wake-up pipe now:
    # otherwise the interpreter's exit hook can write to that pipe while the thread closes it,
    # and prints "OSError: Bad file descriptor" after the run's last line.
    manager = getattr(pool, "_executor_manager_thread", None)
    if manager is not None:
        manager.join(3.0)


def run_settings(config: SimConfig, motion: str, max_steps: int | None,
                 planner_kwargs: dict[str, dict]) -> dict:
    """What makes two runs' records comparable: a record log is only resumed under the same."""
    return {"config": asdict(config), "motion": motion, "max_steps": max_steps, "planner_kwargs": planner_kwargs}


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
    records: str | os.PathLike | None = None,
    address: str | None = None,
) -> list[dict]:
    """Run every planner on every map; one record per (map, planner), in map order.

    ``motion``: ``"discrete"`` or ``"continuous"`` (the simulator), or ``"engine"`` (default: the
    profile's default, :func:`deepexplore.config.default_motion`): through the robot engine on a simulated robot
    (:func:`deepexplore.online.closedloop.run_engine_episode`), Table II's columns.
    ``trajectories``: keep the robot's path (``record["trajectory"]``) on the first this many maps.
    ``workers``: processes, at most one per episode. ``records``: a JSONL log (see
    :class:`~deepexplore.bench.records.RecordLog`) that gets each episode as it finishes; the
    pairs it already holds are not run again. An episode that cannot run (a bad map) gives an
    error record (``success`` False, ``end_reason`` ``"error: ..."``), which is not logged,
    so a rerun tries it again. Everything is checked before the first episode.
    ``address``: a Ray cluster (``HOST:PORT`` of its head, or ``auto``) that plays the episodes
    as Ray tasks instead of ``workers`` local processes (see :mod:`deepexplore.bench.cluster`:
    map files shipped from here, a lost worker retried once); the records are the same.
    """
    motion = default_motion(config) if motion is None else motion if motion == ENGINE else check_motion(motion)
    planner_kwargs = planner_kwargs or {}
    check_episode_count(len(map_specs), len(planners))
    _check_run(planners, map_specs, planner_kwargs, workers)
    if motion == ENGINE:
        refused = privileged(planners)
        if refused:
            raise ValueError(f"--motion engine runs what a robot runs; {', '.join(refused)} read(s) the ground "
                             f"truth, which a robot does not have: leave it out")
    for name in planners:
        check_planner_motion(name, motion)
    if address is not None:  # a cluster that is not there is said now, not after the log is opened
        from deepexplore.bench.cluster import check_address
        check_address(address)
    if map_specs:  # and on a map the profile cannot run (e.g. a Dungeon PNG with --profile large)
        check_profile_fits(load_map(map_specs[0]), config)
    jobs = [Job(spec, name, config, tuple(planner_kwargs.items()), max_steps, motion, i < trajectories)
            for i, spec in enumerate(map_specs) for name in planners]
    log = RecordLog(records, run_settings(config, motion, max_steps, planner_kwargs)) if records else None
    done = log.open() if log else {}
    for note in log.skipped_notes() if log else []:
        print(note, file=sys.stderr)
    # A saved record counts unless this run keeps trajectories and the saved one has none.
    need_trajectory = {j.key for j in jobs if j.keep_trajectory}
    done = {k: r for k, r in done.items() if "trajectory" in r or k not in need_trajectory}
    pending = [j for j in jobs if j.key not in done]
    if progress and len(pending) < len(jobs):
        print(f"resuming: {len(jobs) - len(pending)} of {len(jobs)} episodes already in {records}", file=sys.stderr)
    bar = tqdm(total=len(jobs), initial=len(jobs) - len(pending), desc="benchmark", unit="episode",
               disable=not progress, dynamic_ncols=True)
    episodes = _episodes(pending, worker_count(workers, len(pending)), address)
    try:
        for rec in episodes:
            if log is not None and not is_error(rec):
                log.append(rec)
            done[rec["map"], rec["planner"]] = rec
            bar.update(1)
    finally:
        episodes.close()  # stops the workers now if the loop ended early (an interrupt)
        bar.close()
        if log is not None:
            log.close()
    return [done[j.key] for j in jobs]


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
    ran = [r for r in records if not is_error(r)]
    return bool(ran) and "makespan_s" in ran[0]


def _continuous_stats(rs: list[dict]) -> dict:
    """Table II's columns over the episodes that ran (NaN where none did)."""
    keys = ("distance_m", "makespan_s", "m2_per_m", "m2_per_s")
    if not rs:
        return {**{f"{k}_{s}": float("nan") for k in keys for s in ("mean", "std")},
                **{f"planning_ms_{s}": float("nan") for s in ("mean", "std", "median", "p95")},
                "steps": 0, "guard_fired_mean": float("nan"), "fallback_share": float("nan"),
                "explored_disc_mean": float("nan")}
    row = {}
    for key in keys:
        v = np.array([r[key] for r in rs], dtype=float)
        row[key + "_mean"], row[key + "_std"] = float(v.mean()), float(v.std())
    steps = np.concatenate([np.asarray(r["planning_ms"], dtype=float) for r in rs])
    row.update(planning_ms_mean=float(steps.mean()), planning_ms_std=float(steps.std()),
               planning_ms_median=float(np.median(steps)),
               planning_ms_p95=float(np.percentile(steps, 95)), steps=int(steps.size))
    guards = [[r.get(k) for k in ("guard_fired", "planner_guard_fired") if r.get(k) is not None] for r in rs]
    row["guard_fired_mean"] = float(np.mean([sum(g) for g in guards])) if all(guards) else float("nan")
    row.update(_decision_stats(rs))
    return row


def _decision_stats(rs: list[dict]) -> dict:
    """The share of decisions not made by the planner (rescue, guard, escape, grid fallback)
    over every decision of the episodes, and the mean disc coverage; NaN where not recorded."""
    counted = [r for r in rs if r.get("fallback_decisions") is not None and r.get("decisions")]
    share = (sum(r["fallback_decisions"] for r in counted) / sum(r["decisions"] for r in counted)
             if counted else float("nan"))
    disc = [r["explored_disc"] for r in rs if r.get("explored_disc") is not None]
    return {"fallback_share": float(share), "explored_disc_mean": float(np.mean(disc)) if disc else float("nan")}


def _discrete_stats(rs: list[dict]) -> dict:
    """Table I's columns over the episodes that ran (NaN where none did)."""
    if not rs:
        return dict.fromkeys(("distance_mean", "distance_std", "steps_mean", "planning_ms_median", "setup_ms_mean"),
                             float("nan"))
    d = np.array([r["distance"] for r in rs])
    return dict(distance_mean=float(d.mean()), distance_std=float(d.std()),
                steps_mean=float(np.mean([r["steps"] for r in rs])),
                planning_ms_median=float(np.median([r["planning_ms_median"] for r in rs])),
                setup_ms_mean=float(np.mean([r.get("setup_ms", 0.0) for r in rs])))


def summarize(records: list[dict], baseline: str | None = "nearest") -> list[dict]:
    """Per-planner summary rows, in first-seen planner order.

    Discrete records: mean ± std path length, success rate, steps, planning ms, setup time.
    Continuous records (Table II): mean ± std over episodes of distance (m), makespan (s),
    m^2/m and m^2/s; per-step planning time pooled over every step of every episode (mean,
    std, median, p95, in ms); guard firings per episode (the simulator's oscillation guard
    plus the planner's own loop guard, e.g. drl's). ``vs_<baseline>``: paired gain in
    distance (and, continuous, in makespan) against the baseline planner. Error records (an
    episode that could not run) count in ``episodes`` and as failures in ``success``, are
    left out of the other columns, and are counted in ``errors`` (present only when > 0).
    """
    planners = list(dict.fromkeys(r["planner"] for r in records))
    by = {p: [r for r in records if r["planner"] == p] for p in planners}
    base = {r["map"]: r for r in by.get(baseline, [])} if baseline else {}
    continuous = is_continuous(records)
    rows = []
    for p in planners:
        rs = by[p]
        ran = [r for r in rs if not is_error(r)]
        row: dict = {"planner": p, "episodes": len(rs), "success": float(np.mean([r["success"] for r in rs])),
                     "explored_mean": float(np.mean([r["explored"] for r in ran])) if ran else float("nan")}
        row.update(_continuous_stats(ran) if continuous else _discrete_stats(ran))
        gains = {"": "distance_m", "_makespan": "makespan_s"} if continuous else {"": "distance"}
        if base and p != baseline:
            for suffix, key in gains.items():
                g = _paired_gain(rs, base, key)
                if g is not None:
                    row[f"vs_{baseline}{suffix}"] = g
        if len(ran) < len(rs):
            row["errors"] = len(rs) - len(ran)
        rows.append(row)
    return rows


def _error_note(rows: list[dict]) -> list[str]:
    """A line under the table when episodes could not run, so they are not mistaken for slow ones."""
    failed = [(r["planner"], r["errors"]) for r in rows if r.get("errors")]
    if not failed:
        return []
    total = sum(n for _, n in failed)
    return [f"{total} episode(s) could not run and count as failures (end_reason 'error: ...'): "
            + ", ".join(f"{p} {n}" for p, n in failed)]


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
    return "\n".join(lines + _error_note(rows))


def _maybe(value: float, fmt: str) -> str:
    return "—" if not np.isfinite(value) else fmt.format(value)


def _format_continuous(rows: list[dict], baseline: str | None) -> str:
    def pm(r, key, fmt):
        return f"{format(r[key + '_mean'], fmt)} ± {format(r[key + '_std'], fmt)}"

    key = "vs_" + (baseline or "")
    cols = [("planner", _name_width(rows, 12)), ("success", 8), ("distance m", 17), ("makespan s", 17),
            ("plan s/step", 15), ("median ms", 9), ("p95 ms", 8), ("m²/m", 12), ("m²/s", 12), ("guard", 6),
            ("fallback", 8), ("disc %", 7), ("dist vs " + (baseline or "-"), 16)]
    head = " ".join(f"{c:<{w}}" if i == 0 else f"{c:>{w}}" for i, (c, w) in enumerate(cols))
    lines = [head, "-" * len(head)]
    for r in rows:
        plan = f"{r['planning_ms_mean'] / 1e3:.3f} ± {r['planning_ms_std'] / 1e3:.3f}"
        vs = f"{100 * r[key]:+.1f} %" if key in r else "—"
        cells = [r["planner"], f"{100 * r['success']:.0f} %", pm(r, "distance_m", ".0f"),
                 pm(r, "makespan_s", ".0f"), plan, f"{r['planning_ms_median']:.1f}",
                 f"{r['planning_ms_p95']:.1f}", pm(r, "m2_per_m", ".2f"), pm(r, "m2_per_s", ".2f"),
                 _maybe(r["guard_fired_mean"], "{:.1f}"), _maybe(100 * r["fallback_share"], "{:.1f} %"),
                 _maybe(100 * r["explored_disc_mean"], "{:.2f}"), vs]
        lines.append(" ".join(f"{c:<{w}}" if i == 0 else f"{c:>{w}}"
                              for i, (c, (_, w)) in enumerate(zip(cells, cols, strict=True))))
    return "\n".join(lines + _error_note(rows))


def _without(records: list[dict], keys: tuple[str, ...]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in keys} for r in records]


def write_csv(records: list[dict], path: str | Path) -> None:
    """Per-episode records, one row each, columns in first-seen order (lists left out); written
    atomically. Error records' few columns come after the others, so they do not reorder them."""
    flat = _without(records, LIST_KEYS)
    ordered = [r for r in flat if not is_error(r)] + [r for r in flat if is_error(r)]
    keys = list(dict.fromkeys(k for r in ordered for k in r))
    with atomic_output(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(flat)


def write_json(records: list[dict], rows: list[dict], path: str | Path, per_step: bool = False,
               coverage: bool = False) -> None:
    """Summary rows and per-episode records, written atomically; ``per_step`` keeps every step's
    planning time (needed to pool the per-step statistics of several files later), ``coverage``
    the coverage curves (to redraw the coverage figure from the file)."""
    dropped = JSON_DROPPED + (() if per_step else ("planning_ms",)) + (() if coverage else ("coverage",))
    write_text_atomic(path, json.dumps({"summary": rows, "episodes": _without(records, dropped)}, indent=1))


def plot(records: list[dict], path: str | Path, title: str = "") -> None:
    """Box plot of path length per planner, with the mean marked (like the paper's Fig. 6);
    written atomically."""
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
    with atomic_output(path, suffix=Path(path).suffix or ".png") as tmp:  # no suffix: matplotlib's PNG
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


#: The explored shares at which ``coverage_curves`` notes the mean distance driven so far.
COVERAGE_MARKS = (0.5, 0.8, 0.9, 0.95)
#: The explored share from which ``plot_coverage``'s second panel enlarges the curves.
COVERAGE_TAIL_FROM = 0.85


def coverage_curves(records: list[dict], grid_points: int = 200) -> dict[str, dict]:
    """Per planner, the explored share of its episodes on a common distance grid.

    Each episode's curve is a step function of the distance driven, held at its last share
    after the episode ended, so that a planner's mean at distance d covers every episode.
    Returns ``{planner: {"distance": (G,), "mean", "q25", "q75": (G,), "episodes": n,
    "end": mean final distance, "to": {share: mean distance when it was first reached}}}``
    for the shares of ``COVERAGE_MARKS`` (None where an episode never reached it); episodes
    without a curve (error records) are left out, and a planner with
    none is missing.
    """
    ran = [r for r in records if not is_error(r) and r.get("coverage")]
    if not ran:
        return {}
    longest = max(r["coverage"][-1][0] for r in ran)
    grid = np.linspace(0.0, longest, grid_points)
    out: dict[str, dict] = {}
    for planner in dict.fromkeys(r["planner"] for r in ran):
        rows, ends, reached = [], [], {m: [] for m in COVERAGE_MARKS}
        for r in ran:
            if r["planner"] != planner:
                continue
            d, e = np.asarray(r["coverage"], dtype=float).T
            rows.append(e[np.clip(np.searchsorted(d, grid, side="right") - 1, 0, None)])
            ends.append(d[-1])
            for m in COVERAGE_MARKS:
                reached[m].append(d[np.argmax(e >= m)] if (e >= m).any() else np.nan)
        shares = np.array(rows)
        to = {m: None if np.isnan(v).any() else float(np.mean(v)) for m, v in reached.items()}
        out[planner] = {"distance": grid, "mean": shares.mean(0), "q25": np.percentile(shares, 25, axis=0),
                        "q75": np.percentile(shares, 75, axis=0), "episodes": len(rows),
                        "end": float(np.mean(ends)), "to": to}
    return out


def format_coverage_table(records: list[dict]) -> str:
    """Mean distance driven until each share of ``COVERAGE_MARKS`` was explored, and to the end,
    per planner ("-" where some episode never got there)."""
    curves = coverage_curves(records)
    if not curves:
        return "no coverage curves (error records have none)"
    unit = "m" if is_continuous(records) else "cells"
    width = _name_width([{"planner": p} for p in curves], 10)
    head = f"{'planner':<{width}} " + " ".join(f"{'to ' + format(m, '.0%'):>9}" for m in COVERAGE_MARKS)
    lines = [f"distance driven ({unit}) until the share of the reachable free area was explored",
             head + f" {'to the end':>11}  episodes"]
    for planner, c in curves.items():
        cells = " ".join(f"{'-' if c['to'][m] is None else format(c['to'][m], '.1f'):>9}" for m in COVERAGE_MARKS)
        lines.append(f"{planner:<{width}} {cells} {c['end']:>11.1f}  {c['episodes']:>8}")
    return "\n".join(lines)


def plot_coverage(records: list[dict], path: str | Path, title: str = "") -> None:
    """Explored share against distance driven, one line per planner (the mean over its
    episodes, shaded between the quartiles), like the paper's large-scale comparison figure;
    a second panel enlarges the curves above ``COVERAGE_TAIL_FROM``, where planners that
    explore at the same pace part (the pockets left behind). Written atomically; raises
    ValueError when no record has a curve."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = coverage_curves(records)
    if not curves:
        raise ValueError("no episode record has a coverage curve (only error records: no episode ran)")
    unit = "m" if is_continuous(records) else "cells"
    fig, (ax, tail) = plt.subplots(1, 2, figsize=(11, 4.2), gridspec_kw={"width_ratios": [3, 2]})
    for planner, c in curves.items():
        for a in (ax, tail):
            (line,) = a.plot(c["distance"], 100 * c["mean"], lw=1.6,
                             label=f"{planner} (mean end {c['end']:.0f} {unit})")
            a.fill_between(c["distance"], 100 * c["q25"], 100 * c["q75"], color=line.get_color(), alpha=0.15, lw=0)
    ax.set_xlabel(f"distance driven ({unit})")
    ax.set_ylabel("explored, % of the reachable free area")
    n = max(c["episodes"] for c in curves.values())
    ax.set_title(title or f"{n} maps")
    ax.set_ylim(0, 101)
    ax.legend(loc="lower right", fontsize=8)
    # The tail: from where the first planner's mean passes the tail's share to the end of the
    # common distance grid (the longest episode's end).
    starts = [c["distance"][np.argmax(c["mean"] >= COVERAGE_TAIL_FROM)] for c in curves.values()
              if (c["mean"] >= COVERAGE_TAIL_FROM).any()]
    if starts:
        tail.set_xlim(min(starts), next(iter(curves.values()))["distance"][-1])
    tail.set_ylim(100 * COVERAGE_TAIL_FROM, 100.5)
    tail.set_xlabel(f"distance driven ({unit})")
    tail.set_title(f"the last {1 - COVERAGE_TAIL_FROM:.0%}")
    for a in (ax, tail):
        a.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_output(path, suffix=Path(path).suffix or ".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
