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
The parts live beside it: the worker pool in :mod:`deepexplore.bench.pool`, the statistics in
:mod:`deepexplore.bench.summary`, the printed tables in :mod:`deepexplore.bench.tables`, the CSV
and JSON files in :mod:`deepexplore.bench.writers` and the figures in :mod:`deepexplore.bench.plots`.
"""

from __future__ import annotations

import os
import sys
from dataclasses import asdict

from tqdm import tqdm

from deepexplore.bench.jobs import Job
from deepexplore.bench.pool import episodes as _episodes
from deepexplore.bench.pool import worker_count
from deepexplore.bench.records import RecordLog, is_error
from deepexplore.config import ENGINE_MOTION, SMALL, SimConfig, check_motion, default_motion
from deepexplore.maps import load_map
from deepexplore.online.engine_config import privileged
from deepexplore.planners import check_planner_motion, make_planner
from deepexplore.sim.explorer import check_profile_fits

#: ``motion`` of episodes played through the robot engine (``benchmark --motion engine``).
ENGINE = ENGINE_MOTION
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
