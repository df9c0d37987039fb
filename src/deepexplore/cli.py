"""``deepexplore explore | benchmark | train``."""

from __future__ import annotations

import argparse
import contextlib
import errno
import json
import math
import os
import signal
import sys
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from matplotlib.backend_bases import FigureCanvasBase
from PIL import Image

from deepexplore.bench import (
    format_coverage_table,
    format_table,
    plot,
    plot_coverage,
    run_benchmark,
    summarize,
    write_csv,
    write_json,
)
from deepexplore.bench.cluster import ClusterError
from deepexplore.bench.records import RecordLogWriteError, check_regular, hold, is_error, partial_path, saved_pairs
from deepexplore.bench.runner import check_episode_count
from deepexplore.config import ENGINE_MOTION, PROFILES, default_motion, profile_for_map
from deepexplore.maps import MapError, list_map_specs, load_map
from deepexplore.online import EngineConfig, ExplorationEngine, load_occupancy_grid, parse_pose
from deepexplore.online.closedloop import run_episode
from deepexplore.online.engine import privileged
from deepexplore.outputs import OutputPathError, atomic_output, check_output_path
from deepexplore.planners import make_planner, parse_planner_spec
from deepexplore.planners.drl import MAX_SHIFTS
from deepexplore.policy.checkpoint import default_policy_path
from deepexplore.rl.command import add_train_arguments
from deepexplore.rl.command import main as train_main
from deepexplore.runtime import configure_allocator
from deepexplore.sensing.occupancy import GridError
from deepexplore.signals import exit_code_of, interrupts_raise
from deepexplore.sim.episode import make_explorer
from deepexplore.sim.explorer import fit_to_profile, reach_areas
from deepexplore.specs import parse_point, split_specs
from deepexplore.viz import GifFrames, plot_trajectories, render_frame, save_gif, save_png


def _parse_start(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    point = parse_point(text, int)
    if point is None:
        # A MapError, so that cmd_explore reports it like every other bad input (exit code 2).
        raise MapError(f"--start must be X,Y in cells (e.g. --start 320,240), got {text!r}")
    return point


def _int_or_none(text: str) -> int | None:
    """``text`` as a whole number, or None (each flag's parser words its own error)."""
    try:
        return int(text)
    except ValueError:
        return None


def _shift_count(text: str) -> int:
    value = _int_or_none(text)
    if value is None or not 1 <= value <= MAX_SHIFTS:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1 and at most {MAX_SHIFTS} (1: the policy "
                                         f"alone), got {text!r}")
    return value


def _whole(minimum: int):
    """An argparse type: a whole number >= ``minimum``."""
    def parse(text: str) -> int:
        value = _int_or_none(text)
        if value is None or value < minimum:
            raise argparse.ArgumentTypeError(f"must be a whole number >= {minimum}, got {text!r}")
        return value
    return parse


def _available_cpus() -> int:
    """CPUs this process may run on (the affinity mask, which containers and taskset narrow)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _worker_flag(text: str) -> int:
    """``--workers``: 1 up to MAX_WORKERS_PER_CPU per CPU (each worker holds a simulator and models)."""
    most = MAX_WORKERS_PER_CPU * _available_cpus()
    value = _int_or_none(text)
    if value is None or not 1 <= value <= most:
        raise argparse.ArgumentTypeError(f"must be a whole number from 1 to {most} ({MAX_WORKERS_PER_CPU} per CPU "
                                         f"here), got {text!r}")
    return value


def _add_policy_shifts(parser: argparse.ArgumentParser) -> None:
    """``--policy-shifts``, shared by ``explore`` and ``benchmark``."""
    parser.add_argument("--policy-shifts", type=_shift_count, default=None, metavar="K",
                        help="the drl planner averages its policy over this many copies of each observation with "
                             "the node coordinates translated (default 1: the policy alone; see DRLPlanner, "
                             "'Shift ensemble')")


def _planner_kwargs(args, planners: list[str]) -> dict[str, dict]:
    """--checkpoint and --policy-shifts for every drl-family spec among ``planners``
    (``drl``, ``drl-dense``, with or without settings, e.g. ``drl:precision=fp32``); a setting
    the spec gives itself wins, and a clash is refused rather than silently dropped."""

    flags = {"checkpoint": getattr(args, "checkpoint", None), "shifts": getattr(args, "policy_shifts", None)}
    kwargs: dict[str, dict] = {}
    for spec in planners:
        name, settings = parse_planner_spec(spec)
        if name not in ("drl", "drl-dense"):
            continue
        for key, value in flags.items():
            if value is None:
                continue
            if key in settings and settings[key] != value:
                flag = "--checkpoint" if key == "checkpoint" else "--policy-shifts"
                raise ValueError(f"planner {spec!r} sets {key}={settings[key]!r} and {flag} says {value!r}; "
                                 f"give it once")
            kwargs.setdefault(spec, {})[key] = value
    return kwargs


def _default_planner() -> str:
    return "drl" if default_policy_path().is_file() else "nearest"


# An explore picture is (width x scale) x (height x scale) pixels, about 10 bytes each while it
# is drawn and saved: 16 million pixels are ~160 MB (--scale 100 on a 640 x 480 map needed > 8 GB).
MAX_PICTURE_PIXELS = 16_000_000


def _picture_scale(scale: int | None, width: int, height: int) -> int:
    """Pixels per cell of explore's PNG / GIF: ``scale``, checked, or the default."""
    top = max(1, math.isqrt(MAX_PICTURE_PIXELS // (width * height)))
    if scale is None:
        # Pictures at least ~640 px wide: a 130 m office at 0.4 m cells is only 325 cells wide.
        return min(4, -(-640 // width), top)
    if not 1 <= scale <= top:
        size = f"; {scale} would make {width * scale} x {height * scale}" if scale > top else ""
        raise ValueError(f"--scale must be a positive integer in [1, {top}] for this {width} x {height} map "
                         f"(pictures are at most {MAX_PICTURE_PIXELS:,} pixels{size}), got {scale}")
    return scale


def _check_picture_outputs(args) -> None:
    """--png and --gif can be written, checked before the episode runs (not after it)."""


    Image.init()
    writable = {ext.lstrip(".") for ext, fmt in Image.registered_extensions().items() if fmt in Image.SAVE}
    for path, flag in ((args.png, "--png"), (args.gif, "--gif")):
        if path:
            check_output_path(path, flag, writable)


def _explore_setup(args):
    """(map, planner, profile, motion, simulator or None, picture scale) of ``explore``; bad
    input raises a ValueError (MapError, SpecError, CheckpointError, OutputPathError) or
    FileNotFoundError. The engine's episodes have no simulator (``online.closedloop``)."""

    _check_picture_outputs(args)
    gridmap = load_map(args.map, start=_parse_start(args.start))
    config = PROFILES[args.profile or profile_for_map(gridmap.metric)]
    planner_name = args.planner or _default_planner()
    motion = args.motion or default_motion(config)
    if motion == ENGINE_MOTION and privileged([planner_name]):
        if args.motion is not None:
            raise ValueError(f"--motion engine runs what a robot runs; planner {planner_name!r} reads the ground "
                             f"truth, which a robot does not have: use --motion continuous (the simulator)")
        motion = config.motion  # the simulator, the one loop that holds the ground truth
    planner = make_planner(planner_name, **_planner_kwargs(args, [planner_name]).get(planner_name, {}))
    if motion == ENGINE_MOTION:
        sim = None
        planned = fit_to_profile(gridmap, config)  # the planning grid's size, for the picture scale
    else:
        sim = make_explorer(gridmap, config, motion)
        planned = sim.map  # resampled to the profile's cell size where it had another
    return gridmap, planner, config, motion, sim, _picture_scale(args.scale, planned.width, planned.height)


def _coverage_words(config) -> str:
    """The coverage criterion in words (SimConfig.covered)."""
    if config.done_explored_ratio is not None:
        return f"{100 * config.done_explored_ratio:g} % of the reachable area known"
    return f"at most {config.done_unknown_cells} reachable cells unknown"


def _explore_episode(args, gridmap, planner, config, motion, sim, scale):
    """(result, frames, final frame or None) of ``explore``'s episode, played by the one entry
    point of an episode (``online.closedloop.run_episode``), as the benchmark plays it."""

    frames = GifFrames()  # bounded: a long episode keeps every k-th frame (MAX_GIF_FRAMES)
    if motion == ENGINE_MOTION:
        last: list = []

        def keep(view) -> None:
            last[:] = [view]
            if args.gif:
                frames.offer(lambda: render_frame(view, scale))

        result = run_episode(gridmap, planner, config, motion, max_steps=args.max_steps, on_step=keep)
        if args.gif and last:
            frames.finish(lambda: render_frame(last[0], scale))
        return result, frames, render_frame(last[0], scale) if last and args.png else None
    on_step = (lambda s: frames.offer(lambda: render_frame(s, scale))) if args.gif else None
    if args.gif:
        frames.offer(lambda: render_frame(sim, scale))
    result = run_episode(gridmap, planner, config, motion, max_steps=args.max_steps, sim=sim, on_step=on_step)
    if args.gif:
        frames.finish(lambda: render_frame(sim, scale))
    return result, frames, render_frame(sim, scale) if args.png else None


def cmd_explore(args) -> int:

    try:
        gridmap, planner, config, motion, sim, scale = _explore_setup(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        result, frames, final = _explore_episode(args, gridmap, planner, config, motion, sim, scale)
    except KeyboardInterrupt:
        print("interrupted: the episode did not finish; nothing written", file=sys.stderr)
        return 130
    print(f"map           {gridmap.name} ({gridmap.width} x {gridmap.height} cells)")
    planned = config.for_map(gridmap.resolution, gridmap.metric)
    if planned.metric and abs(planned.resolution - gridmap.resolution) > 1e-9:
        print(f"planning on   {planned.resolution:g} m cells (the map's {gridmap.resolution:g} m resampled; "
              f"robot radius {planned.robot_radius:g} m)")
    print(f"planner       {planner.name}")
    ending = "done" if result.success else "NOT done: " + result.end_reason
    if motion == ENGINE_MOTION:
        print(f"motion        engine (what a robot runs: the planning engine on a simulated robot at "
              f"{config.robot_speed:g} m/s)")
    elif result.continuous:
        print(f"motion        continuous ({config.robot_speed:g} m/s, replanning every {config.replan_period_s:g} s)")
    if result.continuous:
        areas = reach_areas(gridmap, config) if result.explored_disc is not None else None
        closed = areas is not None and areas.closed
        words = _coverage_words(config) + (" of the planning grid, which closed gaps: see the note" if closed else "")
        print(f"path length   {result.distance_m:.1f} m (at {words})")
        print(f"makespan      {result.makespan_s:.1f} s (planning {result.think_s:.1f} s)")
        if result.robot_done_m is not None:
            print(f"robot's stop  {result.robot_done_m:.1f} m, {result.robot_done_s:.1f} s (the engine said "
                  f"{result.end_reason} on its belief)")
        guard = (result.guard_fired or 0) + (result.planner_guard_fired or 0)
        print(f"decisions     {result.decisions} ({result.fallback_decisions} not the planner's; "
              f"guards fired {guard} times)")
        if closed:
            # The planning grid closed gaps the robot's disc passes: a share of its area can read
            # "100 %" of a near-empty area, so the headline is the disc's share on the map's cells.
            ratio = config.done_explored_ratio if config.done_explored_ratio is not None else 0.99
            if result.success and result.explored_disc < ratio:
                ending = (f"NOT done: {100 * ratio:g} % of the planning grid's area is known, but only "
                          f"{100 * result.explored_disc:.2f} % of the disc's")
            print(f"explored      {100 * result.explored_disc:.2f} % of what a {areas.robot_radius:g} m disc reaches "
                  f"on the map's cells ({areas.disc_m2:.0f} m²); {100 * result.explored:.2f} % of the planning "
                  f"grid's reachable {areas.planning_m2:.0f} m² ({ending})")
            print(f"note: {areas.note()}", file=sys.stderr)
        else:
            disc = ("" if result.explored_disc is None
                    else f"; {100 * result.explored_disc:.2f} % of what the robot's disc reaches")
            print(f"explored      {100 * result.explored:.2f} % of reachable free space, {result.explored_m2:.0f} m²"
                  f"{disc} ({ending})")
    else:
        metres = f" ({result.distance_m:.1f} m)" if gridmap.metric else ""
        print(f"path length   {result.distance_cells:.1f} cells{metres}")
        print(f"steps         {result.steps}")
        print(f"explored      {100 * result.explored:.2f} % of reachable free space ({ending})")
    print(f"planning ms   median {1e3 * result.planning_s_median:.2f}, p95 {1e3 * result.planning_s_p95:.2f}")
    if args.png:
        with atomic_output(args.png) as tmp:  # never a half-written picture where one is expected
            save_png(final, tmp)
        print(f"wrote {args.png}")
    if args.gif:
        with atomic_output(args.gif) as tmp:
            save_gif(frames.frames, tmp)
        print(f"wrote {args.gif} ({frames.describe()})")
    return 0 if result.success else 1


# Where each benchmark output goes, in the order they are written: the JSON first, so a failing
# CSV or figure cannot cost the records.
BENCH_OUTPUTS = ("--json", "--csv", "--plot", "--coverage", "--trajectories")
FIGURE_OUTPUTS = ("--plot", "--coverage", "--trajectories")
MAX_WORKERS_PER_CPU = 4  # beyond this, more workers only add memory (~450 MB each) and contention


def _benchmark_outputs(args) -> dict[str, Path]:
    """The output files asked for, each checked before any episode runs, by flag."""

    outputs: dict[str, Path] = {}
    for flag in BENCH_OUTPUTS + ("--records",):
        path = getattr(args, flag.lstrip("-"))
        if path is None:
            continue
        suffixes = None
        if flag in FIGURE_OUTPUTS:
            suffixes = FigureCanvasBase.get_supported_filetypes()
        outputs[flag] = check_output_path(path, flag, suffixes)
    seen: dict[str, str] = {}
    for flag, path in outputs.items():
        other = seen.setdefault(os.path.realpath(path), flag)
        if other != flag:
            raise OutputPathError(f"{other} and {flag} both write {path}; give each its own file")
    return outputs


def _records_path(outputs: dict[str, Path]) -> tuple[Path | None, bool]:
    """The record log and whether it was asked for: ``--records``, else beside the first output
    (kept only until every output is written), else none (nothing to resume into)."""

    if "--records" in outputs:
        check_regular(outputs["--records"])  # a FIFO would block the run; a device is no log
        return outputs["--records"], True
    first = next((outputs[f] for f in BENCH_OUTPUTS if f in outputs), None)
    if first is None:
        return None, False
    path = check_output_path(partial_path(first), "--records")
    check_regular(path)
    return path, False


def _benchmark_inputs(args):
    """Planners, map specs, outputs and record log, every one checked: nothing has run yet."""

    planners = split_specs(args.planners)
    if not planners:
        raise ValueError(f"--planners {args.planners!r} names no planner; give at least one, e.g. "
                         "--planners nearest,utility")
    check_episode_count(args.n, len(planners), args.offset)  # before a billion map names are built
    specs = list_map_specs(args.maps, args.n + args.offset)[args.offset:]
    if not specs:
        raise ValueError(f"--maps {args.maps} has no maps after --offset {args.offset}; lower --offset")
    _benchmark_profile_and_motion(args, planners, specs[0])
    outputs = _benchmark_outputs(args)
    return planners, specs, outputs, _records_path(outputs)


def _benchmark_profile_and_motion(args, planners: list[str], first_spec: str) -> None:
    """Fill in ``args.profile`` (from the first map's units) and ``args.motion`` (the
    profile's default) where they were not given."""

    if args.profile is None:
        args.profile = profile_for_map(load_map(first_spec).metric)
    if args.motion is None:
        args.motion = default_motion(PROFILES[args.profile])
        refused = privileged(planners)
        if args.motion == ENGINE_MOTION and refused:
            raise ValueError(f"{', '.join(refused)} read(s) the ground truth, which the robot engine (the default "
                             f"motion on the {args.profile!r} profile: what a robot runs) does not have; give "
                             f"--motion continuous to run every planner in the simulator, or leave it out")


def _write_trajectories(records: list[dict], spec: str, path: Path, profile: str) -> None:

    first = [r for r in records if r["map"] == spec and not is_error(r)]
    if not first:
        raise ValueError(f"no episode on the first map ({spec}) ran, so there is no trajectory to draw")
    with atomic_output(path) as tmp:
        plot_trajectories(load_map(spec), first, tmp, title=f"{spec} ({profile} profile)")


def _write_benchmark_outputs(args, records: list[dict], rows: list[dict], specs: list[str],
                             outputs: dict[str, Path]) -> int:
    """Write each output asked for, each on its own: one failing does not stop the others.
    Returns how many failed."""

    writers = {
        "--json": lambda p: write_json(records, rows, p, per_step=args.json_steps, coverage="--coverage" in outputs),
        "--csv": lambda p: write_csv(records, p),
        "--plot": lambda p: plot(records, p, title=f"{args.maps}: {len(specs)} maps"),
        "--coverage": lambda p: plot_coverage(records, p, title=f"{args.maps}: {len(specs)} maps"),
        "--trajectories": lambda p: _write_trajectories(records, specs[0], p, args.profile),
    }
    failed = 0
    for flag, write in writers.items():
        if flag not in outputs:
            continue
        try:
            write(outputs[flag])
        except Exception as e:  # the records are safe in the log; say what failed and go on
            print(f"error: could not write {flag} {outputs[flag]}: {e}", file=sys.stderr)
            failed += 1
        else:
            print(f"wrote {outputs[flag]}")
    return failed


def _report_errors(records: list[dict]) -> int:
    """One stderr line per map whose episodes could not run; returns how many episodes."""

    by_map: dict[tuple[str, str], list[str]] = {}
    for r in records:
        if is_error(r):
            by_map.setdefault((r["map"], r["end_reason"]), []).append(r["planner"])
    for (spec, reason), names in by_map.items():
        print(f"{reason} (map {spec}; planners {', '.join(names)})", file=sys.stderr)
    return sum(len(v) for v in by_map.values())


def _benchmark_report(args, records, planners, specs, outputs, log, t0, where: str) -> int:

    baseline = "nearest" if "nearest" in planners else None
    rows = summarize(records, baseline=baseline)
    print(format_table(rows, baseline=baseline))
    if args.coverage is not None:
        print(format_coverage_table(records))
    motion = args.motion
    print(f"{len(specs)} maps x {len(planners)} planners ({args.profile} profile, {motion} motion) in "
          f"{time.time() - t0:.1f} s with {where}")
    errors = _report_errors(records)
    failed = _write_benchmark_outputs(args, records, rows, specs, outputs)
    path, asked = log
    if path is not None and errors:
        print(f"kept {path}: once the map is fixed, rerun the same command; only the {errors} failed "
              "episode(s) run again", file=sys.stderr)
    elif path is not None and failed:
        print(f"kept {path}: rerun the same command to write the outputs; no episode runs again", file=sys.stderr)
    elif path is not None and not asked:
        path.unlink(missing_ok=True)  # every record is in the final files now
    return 1 if errors or failed else 0


def _interrupted(e: KeyboardInterrupt, log: Path | None, specs: list[str], planners: list[str]) -> int:
    """The one line said on SIGINT / SIGTERM; returns the shell's code for the signal (128 + n)."""


    signum = int(getattr(e, "signum", signal.SIGINT))
    wanted = {(m, p) for m in specs for p in planners}
    name = signal.Signals(signum).name
    if log is None:
        print(f"interrupted ({name}): nothing saved, as no output file was given (--json, --csv or --records "
              "keep each finished episode)", file=sys.stderr)
    else:
        print(f"interrupted ({name}): {len(saved_pairs(log) & wanted)} of {len(wanted)} episodes saved to {log}; "
              "rerun the same command to resume", file=sys.stderr)
    return exit_code_of(signum)


def _log_write_failed(e: OSError, specs: list[str], planners: list[str]) -> int:
    """The one line said when the record log cannot be written (a full disk); returns 1."""


    wanted = {(m, p) for m in specs for p in planners}
    fix = "free some space" if e.errno in (errno.ENOSPC, errno.EDQUOT) else "fix the cause"
    print(f"error: {e.strerror}; the run stopped with {len(saved_pairs(e.path) & wanted)} of {len(wanted)} "
          f"episodes saved in {e.path}: {fix} and rerun the same command to resume", file=sys.stderr)
    return 1


def cmd_benchmark(args) -> int:


    if args.address is not None and args.workers is not None:
        print(f"error: --workers {args.workers} sets local worker processes; with --address the cluster's CPUs "
              "set how many episodes run at once: leave --workers out", file=sys.stderr)
        return 2
    try:
        planners, specs, outputs, log = _benchmark_inputs(args)
    except (ValueError, MapError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    workers = min(args.workers or 1, len(specs) * len(planners))  # never more workers than episodes
    if args.address is None and workers > _available_cpus():
        print(f"warning: --workers {workers} is more than the {_available_cpus()} CPUs here; the workers share "
              "cores, so each runs slower and its planning times read high", file=sys.stderr)
    t0 = time.time()
    held = contextlib.ExitStack()
    if log[0] is not None:
        try:  # one writer per log, from before it is read until the outputs are written from it
            held.enter_context(hold(log[0]))
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    with held, interrupts_raise():  # SIGINT / SIGTERM: workers stopped, one line said, exit 130 / 143
        try:
            records = run_benchmark(planners, specs, workers=workers, config=PROFILES[args.profile],
                                    planner_kwargs=_planner_kwargs(args, planners), max_steps=args.max_steps,
                                    motion=args.motion, trajectories=1 if args.trajectories else 0,
                                    records=log[0], address=args.address)
            where = f"Ray tasks on the cluster at {args.address}" if args.address else f"{workers} worker(s)"
            return _benchmark_report(args, records, planners, specs, outputs, log, t0, where)
        except (ValueError, FileNotFoundError, MapError, ClusterError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt as e:
            return _interrupted(e, log[0], specs, planners)
        except RecordLogWriteError as e:  # a full disk: stop, keep what the log holds
            return _log_write_failed(e, specs, planners)
        except BrokenProcessPool as e:
            saved = f"finished episodes are in {log[0]}; rerun the same command to resume" if log[0] else \
                "nothing was saved (no output file given)"
            print(f"error: a worker process died ({e}); {saved}", file=sys.stderr)
            return 1


def cmd_plan(args) -> int:
    """``deepexplore plan``: one decision of the planning engine on a saved map_server map (no ROS).
    rc 0 a plan, 1 ``stuck``, 2 refused input (the engine's size bounds included: a GridError
    from ``update`` is a refusal, not a traceback), 130 interrupted."""
    try:
        return _plan(args)
    except KeyboardInterrupt:
        print("interrupted: no plan", file=sys.stderr)
        return 130


def _plan(args) -> int:


    try:
        pose = parse_pose(args.pose)
        engine = ExplorationEngine(EngineConfig(planner=args.planner, profile=args.profile,
                                                robot_radius=args.robot_radius, planning_cell=args.planning_cell))
        grid = load_occupancy_grid(args.map)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        plan = engine.update(grid, pose)
    except GridError as e:  # the planning grid or the inflation over its bound, from the sizes
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(plan.to_dict()) if args.json else plan.summary())
    if plan.status == "stuck":
        _note_empty_map(args.map, grid)
    return 1 if plan.status == "stuck" else 0


def _note_empty_map(path: str, grid) -> None:
    """On stderr, under a ``stuck`` plan: a map with no free cell at all, and what to check.
    Such a map is the engine's to answer (a robot's map before SLAM marked anything), not a
    refusal, but a saved map that reads so is usually a wrong ``negate`` or ``free_thresh``."""
    free_v, _ = grid.thresholds
    if not ((grid.data >= 0) & (grid.data <= free_v)).any():
        print(f"note: {path} has no free cell ({grid.width} x {grid.height} cells read as occupied or unknown), so "
              "no pose can be planned from; if its image does show free space, check negate, free_thresh and mode "
              "in the YAML", file=sys.stderr)


def cmd_train(args) -> int:
    return train_main(args)


PROFILE_HELP = ("small: the paper's Table I setting, in pixels (default for Dungeon PNGs and generated:SEED); "
                "large: metric, the paper's §V-B (default for every metric map: ROS YAML, office, forest; "
                "lengths in metres, planned on cells chosen from the map's resolution and the robot's 0.2 m "
                "radius: 0.4 m on a 0.4 m map, 0.1 m on a 0.05 m one, so that doors stay open)")
MOTION_HELP = ("engine: what a robot runs, the planning engine (deepexplore.online) deciding for a simulated "
               "robot that drives each plan (default on metric profiles; oracle and rollout, which read the "
               "ground truth, run in the simulator instead); discrete: decide on arrival at each node (default "
               "on the small profile); continuous: the simulator drives and replans every replan_period_s "
               "(Table II metrics, the paper's large-scale setting; every planner, oracle and rollout included)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="deepexplore", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser("explore", help="explore one map with one planner and report the metrics")
    e.add_argument("--planner", default=None,
                   help="nearest | utility | hierarchical | oracle | drl | drl-dense | nbvp | tare-local | dsvp "
                        "(default: drl if a model is available)")
    e.add_argument("--map", default="generated:0",
                   help="generated:SEED, a Dungeon PNG, or a ROS map YAML (default: generated:0)")
    e.add_argument("--start", default=None, help="start cell X,Y (overrides the map's marker)")
    e.add_argument("--profile", default=None, choices=sorted(PROFILES),
                   help=PROFILE_HELP)
    e.add_argument("--motion", default=None, choices=["discrete", "continuous", "engine"],
                   help=MOTION_HELP)
    e.add_argument("--max-steps", type=_whole(1), default=None,
                   help="cap: decisions (discrete) or this many edges' worth of driving time (continuous); "
                        "default: the profile's")
    e.add_argument("--checkpoint", default=None, help="policy checkpoint for --planner drl")
    _add_policy_shifts(e)
    e.add_argument("--png", default=None, help="write the final belief, graph and path to this PNG")
    e.add_argument("--gif", default=None, help="write an animation of the run to this GIF")
    e.add_argument("--scale", type=int, default=None,
                   help="pixels per cell in the PNG / GIF (default: enough for ~640 px across, at most 4; "
                        f"the picture may have at most {MAX_PICTURE_PIXELS:,} pixels)")
    e.set_defaults(func=cmd_explore)

    b = sub.add_parser("benchmark", help="run several planners on the same maps and print a table")
    b.add_argument("--planners", default="nearest,utility",
                   help="comma-separated planner names: nearest, utility, hierarchical, oracle, drl (the shipped "
                        "model; on the rarefied graph where the profile says so, i.e. --profile large), "
                        "drl-dense (the same model on the dense graph, no rarefaction), and the paper's "
                        "other baselines nbvp, tare-local, dsvp (seeded: NAME:seed=N)")
    b.add_argument("--maps", default="generated",
                   help="a directory of PNG/YAML maps (name order), 'generated' or 'generated:A-B'; "
                        "metric: 'office', 'forest' or 'office:A-B' (0.4 m cells; the large profile)")
    b.add_argument("--n", type=_whole(1), default=100,
                   help="number of maps (first N after --offset); at most 100,000 episodes (maps x planners, "
                        "MAX_EPISODES) a run")
    b.add_argument("--offset", type=_whole(0), default=0,
                   help="skip this many maps of the set first (held-out slices)")
    b.add_argument("--workers", type=_worker_flag, default=None,
                   help="parallel worker processes (default 1): at most one per episode, and a warning beyond the "
                        f"CPUs (at most {MAX_WORKERS_PER_CPU} per CPU); not with --address")
    b.add_argument("--address", default=None, metavar="HOST:PORT|auto",
                   help="play the episodes as Ray tasks on the Ray cluster whose head is at HOST:PORT (auto: the "
                        "cluster this machine belongs to), one CPU each, as many at once as the cluster has CPUs; "
                        "same records, log, resume and outputs as the local pool. Map files are read here and "
                        "shipped to the workers; a worker that dies is retried once. See docs/cluster.md")
    b.add_argument("--profile", default=None, choices=sorted(PROFILES),
                   help=PROFILE_HELP + "; chosen from the first map")
    b.add_argument("--motion", default=None, choices=["discrete", "continuous", "engine"],
                   help=MOTION_HELP)
    b.add_argument("--max-steps", type=_whole(1), default=None,
                   help="cap per episode: decisions (discrete) or this many edges' worth of driving time "
                        "(continuous); default: the profile's max_steps")
    b.add_argument("--checkpoint", default=None, help="policy checkpoint for the drl planner")
    _add_policy_shifts(b)
    b.add_argument("--csv", default=None, help="per-episode records as CSV")
    b.add_argument("--json", default=None, help="summary and per-episode records as JSON")
    b.add_argument("--json-steps", action="store_true",
                   help="also keep every step's planning time in the JSON (large: ~40 KB per large-profile "
                        "run; without it each episode keeps its median and p95)")
    b.add_argument("--plot", default=None, help="box plot of path lengths (PNG)")
    b.add_argument("--coverage", default=None, metavar="PNG",
                   help="explored share against distance driven, the mean of each planner's episodes "
                        "shaded between the quartiles (the paper's large-scale comparison figure); also "
                        "prints the distance each planner needed to reach 50/80/90/95 %% and keeps the "
                        "curves in --json")
    b.add_argument("--trajectories", default=None, metavar="PNG",
                   help="trajectory comparison on the first map: one panel per planner with its path, "
                        "length and time (the paper's Fig. 5)")
    b.add_argument("--records", default=None, metavar="JSONL",
                   help="log each finished episode to this file as it ends, and skip the episodes it already "
                        "holds (same settings), so an interrupted or failed run resumes where it stopped. "
                        "Default: OUT.partial.jsonl beside the first of --json/--csv/--plot/--coverage/--trajectories, "
                        "deleted once every output is written and no episode failed; with no output file, "
                        "no log. Output paths are checked before the first episode; files are written "
                        "atomically, the JSON first")
    b.set_defaults(func=cmd_benchmark)

    t = sub.add_parser("train", help="train a policy (the attention network, or --architecture cnn): a DAgger "
                                     "warm start (imitation), then optionally SAC (see docs/training.md)")
    add_train_arguments(t)
    t.set_defaults(func=cmd_train)

    pl = sub.add_parser("plan", help="the next waypoint on a saved ROS map (YAML + PGM) from a pose, as a robot "
                                     "running the planning engine would get it (docs/robot.md)")
    pl.add_argument("--map", required=True, help="ROS map_server YAML (its image beside it)")
    pl.add_argument("--pose", required=True,
                    help="robot pose X,Y[,YAW] in metres in the map frame (--pose=-1.5,2 when X is negative)")
    pl.add_argument("--planner", default="nearest",
                    help="a belief-only planner: nearest, utility, hierarchical, drl, cnn, ... (default: nearest)")
    pl.add_argument("--profile", default="large", choices=sorted(PROFILES),
                    help="planning grid: large (metric, the default: cells chosen from the map and the robot's "
                         "radius, see --planning-cell) or small (the map's own cells)")
    pl.add_argument("--robot-radius", type=float, default=0.2, help="robot radius in metres (default 0.2)")
    pl.add_argument("--planning-cell", type=float, default=None, metavar="M",
                    help="planning cell in metres (default: the coarsest whole multiple of the map's cell that is at "
                         "most half the robot radius and at most 0.4 m: 0.1 m for a 0.2 m robot on a 0.05 m map)")
    pl.add_argument("--json", action="store_true", help="print the plan as one JSON object")
    pl.set_defaults(func=cmd_plan)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_allocator()  # the networks' activations reuse warm memory (see deepexplore.runtime)
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
