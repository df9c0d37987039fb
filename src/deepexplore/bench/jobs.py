"""One benchmark episode as a job: what the local pool (``bench.pool``) and a Ray cluster
(``bench.cluster``) both run, so that their records are the same.

A :class:`Job` names one planner on one map with the run's settings; :func:`run_job` plays it
through the one entry point of an episode (:func:`deepexplore.online.closedloop.run_episode`)
and returns its flat record, or an error record (:func:`error_record`) when the map or the
planner fails, so that one bad map does not end a run. SIGINT, SIGTERM and SIGHUP while a run
is on: :func:`deepexplore.signals.interrupts_raise`.
"""

from __future__ import annotations

import os
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from deepexplore.config import ENGINE_MOTION, SimConfig
from deepexplore.maps import load_map
from deepexplore.maps.gridmap import GridMap
from deepexplore.online.closedloop import run_episode
from deepexplore.planners import make_planner
from deepexplore.runtime import configure_allocator
from deepexplore.sim.episode import make_explorer

__all__ = ["Job", "error_record", "init_worker", "run_job", "trajectory_on_map"]


@dataclass(frozen=True)
class Job:
    """One episode: one planner on one map (so each finished episode can be saved at once)."""
    map_spec: str
    planner: str
    config: SimConfig
    planner_kwargs: tuple  # ((name, {kwargs}), ...) kept hashable-free but picklable
    max_steps: int | None
    motion: str = "discrete"
    keep_trajectory: bool = False

    @property
    def key(self) -> tuple[str, str]:
        return self.map_spec, self.planner


def init_worker() -> None:
    # One core per worker: planning-time figures are per-core, and workers must not fight.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    configure_allocator()
    torch.set_num_threads(1)


def run_job(job: Job, gridmap: GridMap | None = None) -> dict:
    """Play one episode; a map or planner that fails gives an error record instead of an exception,
    so one bad map does not discard the other episodes. ``gridmap``: the map of ``job.map_spec``
    when the caller has it already (shipped to a Ray worker by ``bench.cluster``), else loaded here."""
    try:
        gridmap = load_map(job.map_spec) if gridmap is None else gridmap
        kwargs = dict(job.planner_kwargs)
        planner = make_planner(job.planner, **kwargs.get(job.planner, {}))
        # The one entry point of an episode (the simulator built here for the simulator's motions,
        # to draw its path at the map's scale); the engine's trajectory is in metres.
        sim = None if job.motion == ENGINE_MOTION else make_explorer(gridmap, job.config, job.motion)
        result = run_episode(gridmap, planner, job.config, job.motion, max_steps=job.max_steps, sim=sim)
        played_on = None if sim is None else sim.map
    except Exception as e:  # reported in the record, the table and the exit code
        return error_record(job.map_spec, job.planner, e)
    rec = result.record()
    rec["map"], rec["planner"] = job.map_spec, job.planner  # the spec as asked, settings included
    if hasattr(planner, "inference_path"):  # which forward pass ran (drl: torch fp32 / int8, onnx, ...)
        rec["inference"] = planner.inference_path
    if result.continuous:
        rec["planning_ms"] = [round(1e3 * t, 3) for t in result.planning_s]
    if job.keep_trajectory:
        rec["trajectory"] = trajectory_on_map(result.trajectory, gridmap, played_on)
    return rec


def trajectory_on_map(trajectory: list, gridmap: GridMap, played_on: GridMap | None) -> list[list[float]]:
    """The robot's path in cells of ``gridmap`` (the map as given), whatever grid it was
    played on: ``played_on`` (the simulator's map, resampled where the profile plans on other
    cells), or None for a path in metres (the robot engine's)."""
    if played_on is gridmap:
        return [[float(x), float(y)] for x, y in trajectory]
    points = np.asarray(trajectory, dtype=np.float64).reshape(-1, 2)
    if played_on is not None:
        points = played_on.metres_of(points)
    return np.round(gridmap.cells_of(points), 3).tolist()


def error_record(map_spec: str, planner: str, error: BaseException) -> dict:
    """The record of an episode that could not run: ``end_reason`` is ``"error: <message>"``."""
    message = str(error).strip().splitlines()[0] if str(error).strip() else ""
    if not isinstance(error, (ValueError, OSError)):  # a bug rather than bad input: say what and where
        tb = traceback.extract_tb(error.__traceback__)
        where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
        message = f"{type(error).__name__}{where}" + (f": {message}" if message else "")
    return {"map": map_spec, "planner": planner, "success": False, "end_reason": f"error: {message}"}
