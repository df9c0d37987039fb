"""``deepexplore explore | benchmark | train``."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from deepexplore.config import PROFILES
from deepexplore.runtime import configure_allocator
from deepexplore.specs import split_specs


def _parse_start(text: str | None) -> tuple[int, int] | None:
    if text is None:
        return None
    from deepexplore.maps import MapError
    try:
        x, y = (int(v) for v in text.split(","))
    except ValueError:
        # A MapError, so that cmd_explore reports it like every other bad input (exit code 2).
        raise MapError(f"--start must be X,Y in cells (e.g. --start 320,240), got {text!r}") from None
    return x, y


def _shift_count(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1 (1: the policy alone), got {text!r}")
    return value


def _add_policy_shifts(parser: argparse.ArgumentParser) -> None:
    """``--policy-shifts``, shared by ``explore`` and ``benchmark``."""
    parser.add_argument("--policy-shifts", type=_shift_count, default=None, metavar="K",
                        help="the drl planner averages its policy over this many copies of each observation with "
                             "the node coordinates translated (default 1: the policy alone; see DRLPlanner, "
                             "'Shift ensemble')")


def _planner_kwargs(args) -> dict[str, dict]:
    kwargs: dict[str, dict] = {}
    for name in ("drl", "drl-dense"):
        if getattr(args, "checkpoint", None):
            kwargs.setdefault(name, {})["checkpoint"] = args.checkpoint
        if getattr(args, "policy_shifts", None) is not None:
            kwargs.setdefault(name, {})["shifts"] = args.policy_shifts
    return kwargs


def _default_planner() -> str:
    from deepexplore.policy.checkpoint import default_policy_path
    return "drl" if default_policy_path().is_file() else "nearest"


def cmd_explore(args) -> int:
    from deepexplore.maps import MapError, load_map
    from deepexplore.planners import make_planner
    from deepexplore.sim.episode import make_explorer, play_episode
    from deepexplore.viz import render_frame, save_gif, save_png

    config = PROFILES[args.profile]
    try:
        gridmap = load_map(args.map, start=_parse_start(args.start))
    except MapError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    planner_name = args.planner or _default_planner()
    try:
        planner = make_planner(planner_name, **_planner_kwargs(args).get(planner_name, {}))
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        sim = make_explorer(gridmap, config, args.motion)
    except MapError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    # Pictures at least ~640 px wide: a 130 m office at 0.4 m cells is only 325 cells wide.
    scale = args.scale if args.scale is not None else min(4, -(-640 // gridmap.width))
    if scale < 1:
        print(f"error: --scale must be a positive integer, got {scale}", file=sys.stderr)
        return 2
    frames: list[np.ndarray] = []
    on_step = (lambda s: frames.append(render_frame(s, scale))) if args.gif else None
    if args.gif:
        frames.append(render_frame(sim, scale))
    result = play_episode(sim, planner, fallback=make_planner("nearest"), max_steps=args.max_steps, on_step=on_step)
    print(f"map           {gridmap.name} ({gridmap.width} x {gridmap.height} cells)")
    print(f"planner       {planner.name}")
    ending = "done" if result.success else "NOT done: " + result.end_reason
    if result.continuous:
        print(f"motion        continuous ({config.robot_speed:g} m/s, replanning every {config.replan_period_s:g} s)")
        print(f"path length   {result.distance_m:.1f} m")
        print(f"makespan      {result.makespan_s:.1f} s (planning {result.think_s:.1f} s)")
        guard = result.guard_fired + result.planner_guard_fired
        print(f"replans       {result.decisions} (oscillation guard fired {guard} times)")
        print(f"explored      {100 * result.explored:.2f} % of reachable free space, {result.explored_m2:.0f} m² "
              f"({ending})")
    else:
        metres = f" ({result.distance_m:.1f} m)" if gridmap.resolution != 1.0 else ""
        print(f"path length   {result.distance_cells:.1f} cells{metres}")
        print(f"steps         {result.steps}")
        print(f"explored      {100 * result.explored:.2f} % of reachable free space ({ending})")
    print(f"planning ms   median {1e3 * result.planning_s_median:.2f}, p95 {1e3 * result.planning_s_p95:.2f}")
    if args.png:
        save_png(render_frame(sim, scale), args.png)
        print(f"wrote {args.png}")
    if args.gif:
        save_gif(frames, args.gif)
        print(f"wrote {args.gif} ({len(frames)} frames)")
    return 0 if result.success else 1


def cmd_benchmark(args) -> int:
    from deepexplore.bench import format_table, plot, run_benchmark, summarize, write_csv, write_json
    from deepexplore.maps import MapError, list_map_specs, load_map
    from deepexplore.viz import plot_trajectories

    planners = split_specs(args.planners)
    config = PROFILES[args.profile]
    motion = args.motion or config.motion
    try:
        specs = list_map_specs(args.maps, args.n + args.offset)[args.offset:]
    except MapError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t0 = time.time()
    try:
        records = run_benchmark(planners, specs, workers=args.workers, config=config,
                                planner_kwargs=_planner_kwargs(args), max_steps=args.max_steps,
                                motion=motion, trajectories=1 if args.trajectories else 0)
    except (ValueError, FileNotFoundError, MapError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    baseline = "nearest" if "nearest" in planners else None
    rows = summarize(records, baseline=baseline)
    print(format_table(rows, baseline=baseline))
    print(f"{len(specs)} maps x {len(planners)} planners ({args.profile} profile, {motion} motion) in "
          f"{time.time() - t0:.1f} s with {args.workers} worker(s)")
    if args.csv:
        write_csv(records, args.csv)
        print(f"wrote {args.csv}")
    if args.json:
        write_json(records, rows, args.json, per_step=args.json_steps)
        print(f"wrote {args.json}")
    if args.plot:
        plot(records, args.plot, title=f"{args.maps}: {len(specs)} maps")
        print(f"wrote {args.plot}")
    if args.trajectories:
        first = [r for r in records if r["map"] == specs[0]]
        plot_trajectories(load_map(specs[0]), first, args.trajectories, title=f"{specs[0]} ({args.profile} profile)")
        print(f"wrote {args.trajectories}")
    return 0


def cmd_train(args) -> int:
    from deepexplore.rl.train import main as train_main
    return train_main(args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="deepexplore", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser("explore", help="explore one map with one planner and report the metrics")
    e.add_argument("--planner", default=None,
                   help="nearest | utility | hierarchical | oracle | drl | drl-dense (default: drl if a model is "
                        "available)")
    e.add_argument("--map", default="generated:0",
                   help="generated:SEED, a Dungeon PNG, or a ROS map YAML (default: generated:0)")
    e.add_argument("--start", default=None, help="start cell X,Y (overrides the map's marker)")
    e.add_argument("--profile", default="small", choices=sorted(PROFILES),
                   help="small: the paper's Table I setting; large: §V-B (0.4 m cells, continuous motion, "
                        "rarefaction)")
    e.add_argument("--motion", default=None, choices=["discrete", "continuous"],
                   help="discrete: decide on arrival at each node; continuous: drive and replan every "
                        "replan_period_s, reporting metres and seconds (default: the profile's, continuous "
                        "for large)")
    e.add_argument("--max-steps", type=int, default=None,
                   help="cap: decisions (discrete) or this many edges' worth of driving time (continuous); "
                        "default: the profile's")
    e.add_argument("--checkpoint", default=None, help="policy checkpoint for --planner drl")
    _add_policy_shifts(e)
    e.add_argument("--png", default=None, help="write the final belief, graph and path to this PNG")
    e.add_argument("--gif", default=None, help="write an animation of the run to this GIF")
    e.add_argument("--scale", type=int, default=None,
                   help="pixels per cell in the PNG / GIF (default: enough for ~640 px across, at most 4)")
    e.set_defaults(func=cmd_explore)

    b = sub.add_parser("benchmark", help="run several planners on the same maps and print a table")
    b.add_argument("--planners", default="nearest,utility",
                   help="comma-separated planner names: nearest, utility, hierarchical, oracle, drl (the shipped "
                        "model; on the rarefied graph where the profile says so, i.e. --profile large), "
                        "drl-dense (the same model on the dense graph, no rarefaction)")
    b.add_argument("--maps", default="generated",
                   help="a directory of PNG/YAML maps (name order), 'generated' or 'generated:A-B'; "
                        "for --profile large: 'office', 'forest' or 'office:A-B' (0.4 m cells)")
    b.add_argument("--n", type=int, default=100, help="number of maps (first N after --offset)")
    b.add_argument("--offset", type=int, default=0, help="skip this many maps of the set first (held-out slices)")
    b.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    b.add_argument("--profile", default="small", choices=sorted(PROFILES),
                   help="small: the paper's Table I setting; large: §V-B (0.4 m cells, continuous motion, "
                        "rarefaction)")
    b.add_argument("--motion", default=None, choices=["discrete", "continuous"],
                   help="discrete: decide on arrival at each node; continuous: drive and replan every "
                        "replan_period_s, Table II metrics (default: the profile's, continuous for large)")
    b.add_argument("--max-steps", type=int, default=None,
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
    b.add_argument("--trajectories", default=None, metavar="PNG",
                   help="trajectory comparison on the first map: one panel per planner with its path, "
                        "length and time (the paper's Fig. 5)")
    b.set_defaults(func=cmd_benchmark)

    try:
        from deepexplore.rl.train import add_train_arguments
    except ImportError:
        add_train_arguments = None
    t = sub.add_parser("train", help="train the attention policy with SAC (see docs/training.md)")
    if add_train_arguments is not None:
        add_train_arguments(t)
    t.set_defaults(func=cmd_train)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    configure_allocator()  # the networks' activations reuse warm memory (see deepexplore.runtime)
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
