"""Learning curves from a run's TensorBoard logs.

    python -m deepexplore.rl.curves runs/NAME [runs/OTHER ...] --out docs/learning_curve.png
        [--x updates] [--reference "warm start=1234.5" ...]

Plots the greedy-evaluation path length on the held-out validation maps against training
time (the ``eval/distance_vs_hours`` scalar, whose step is the run's training seconds), with
the nearest-frontier planner's mean on the same maps as a reference line. A run started with
``--init-policy`` is shifted by the training time of the policy it started from.

``--x updates`` plots against the run's own learner updates instead (DAgger plus SAC; the
``eval/distance`` scalar), which compares runs of one budget, such as a critic ablation, update
for update. ``--reference LABEL=VALUE`` adds a labelled horizontal line (another planner's or
the warm start's mean on the same maps); with references, the nearest planner's line is left out.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def read_scalars(run_dir: str | Path, tag: str) -> list[tuple[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(Path(run_dir) / "tb"), size_guidance={"scalars": 0})
    acc.Reload()
    if tag not in acc.Tags().get("scalars", []):
        return []
    return [(e.step, e.value) for e in acc.Scalars(tag)]


def lineage_seconds(run_dir: str | Path) -> float:
    """Training seconds behind a run's starting policy (``--init-policy``), along the whole chain.

    A run started from another run's policy begins at that policy's training time, so chained
    runs plot as one curve on a common time axis.
    """
    f = Path(run_dir) / "init_policy.json"
    if not f.exists():
        return 0.0
    total, meta = 0.0, json.loads(f.read_text()).get("meta", {})
    while meta:
        total += float(meta.get("training_seconds", 0.0))
        parent = meta.get("init_policy")
        meta = parent.get("meta", {}) if isinstance(parent, dict) else {}
    return total


def plot_learning_curve(run_dirs: list[str | Path], out: str | Path, x: str = "hours",
                        references: dict[str, float] | None = None) -> None:
    """The greedy evaluations of ``run_dirs`` against training hours or updates (``x``)."""
    if x not in ("hours", "updates"):
        raise ValueError(f"x must be 'hours' or 'updates', got {x!r}")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4))
    baseline = None
    for run in run_dirs:
        tag = "eval/distance_vs_hours" if x == "hours" else "eval/distance"
        pts = read_scalars(run, tag)
        if not pts:
            raise SystemExit(f"error: {run} has no {tag} scalars in {Path(run) / 'tb'}")
        if x == "hours":
            offset = lineage_seconds(run)
            xs = [(offset + s) / 3600 for s, _ in pts]
            label = Path(run).name + (f" (starts from a policy trained {offset / 3600:.2f} h)" if offset else "")
        else:
            xs, label = [s for s, _ in pts], Path(run).name
        ax.plot(xs, [v for _, v in pts], marker="o", ms=3, label=label)
        base_file = Path(run) / "eval_baseline.json"
        if base_file.exists():
            b = json.loads(base_file.read_text())
            baseline = sum(b["nearest"]) / len(b["nearest"])
    if baseline is not None and not references:  # references replace it (they are closer, the scale finer)
        ax.axhline(baseline, color="grey", ls="--", label="nearest frontier (same maps)")
        ax.axhline(0.88 * baseline, color="grey", ls=":", label="12 % shorter than nearest")
    for (name, value), style in zip((references or {}).items(), ("-.", ":", (0, (5, 1)), (0, (1, 3))), strict=False):
        ax.axhline(value, color="black", lw=0.8, ls=style, label=f"{name} ({value:.1f})")
    ax.set_xlabel("training time (hours, 2-core CPU)" if x == "hours" else "learner updates")
    ax.set_ylabel("greedy path length on validation maps (cells)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+")
    p.add_argument("--out", default="learning_curve.png")
    p.add_argument("--x", choices=["hours", "updates"], default="hours")
    p.add_argument("--reference", action="append", default=[], metavar="LABEL=VALUE",
                   help="a horizontal line, e.g. 'warm start=1234.5' (repeatable)")
    args = p.parse_args(argv)
    references = {}
    for item in args.reference:
        name, _, value = item.rpartition("=")
        try:
            references[name] = float(value)
        except ValueError:
            p.error(f"--reference {item!r}: expected LABEL=NUMBER, e.g. 'warm start=1234.5'")
        if not name:
            p.error(f"--reference {item!r}: expected LABEL=NUMBER, e.g. 'warm start=1234.5'")
    plot_learning_curve(args.runs, args.out, x=args.x, references=references)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
