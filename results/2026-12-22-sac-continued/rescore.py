"""Scores a training run's snapshots on the wider validation set: a table and a learning-curve
picture (SAC here; the expert-iteration record reuses it with ``--xlabel``).

    python results/2026-12-22-sac-continued/rescore.py RUN_LABEL=DUNGEON.json,GENERATED.json ... \
        --out curve.png --csv scores.csv

Each JSON is a ``deepexplore benchmark --json`` record of the same planners (the warm start,
``drl:checkpoint=compact``, first where present; then a run's snapshots ``policy-NNNNNNN.pt``)
on one validation slice. A planner's score is the mean of its two relative changes against the
warm start (Dungeon slice and generated slice), so that both slices weigh the same whatever
their size. The rule, fixed before any candidate was run on the test slices: the run's
candidate is its snapshot with the lowest score and 100 % success on both slices.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
from pathlib import Path

WARM = "drl:checkpoint=compact,precision=fp32"


def means(path: str) -> dict[str, tuple[float, float]]:
    """planner -> (mean distance, success share) of one benchmark record."""
    return {s["planner"]: (float(s["distance_mean"]), float(s["success"]))
            for s in json.loads(Path(path).read_text())["summary"]}


def updates_of(planner: str) -> int | None:
    m = re.search(r"policy-(\d+)\.pt", planner)
    return int(m.group(1)) if m else None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="LABEL=DUNGEON.json,GENERATED.json")
    p.add_argument("--warm", nargs=2, type=float, metavar=("DUNGEON", "GENERATED"),
                   help="the warm start's means, for records that do not hold it")
    p.add_argument("--warm-planner", default=WARM,
                   help=f"the planner spec of the warm start in the records (default {WARM})")
    p.add_argument("--out", help="learning-curve picture (PNG)")
    p.add_argument("--csv", help="every snapshot's scores")
    p.add_argument("--xlabel", default="SAC updates", help="the picture's x axis (what the snapshots count)")
    args = p.parse_args()
    rows, warm = [], args.warm
    for spec in args.runs:
        label, files = spec.split("=", 1)
        dun, gen = (means(f) for f in files.split(","))
        if args.warm_planner in dun:
            warm = (dun[args.warm_planner][0], gen[args.warm_planner][0])
        if warm is None:
            raise SystemExit(f"{label}: the records hold no warm start ({args.warm_planner}); pass --warm D G")
        for planner, (d, ds) in dun.items():
            u = updates_of(planner)
            if u is None:
                continue
            g, gs = gen[planner]
            score = 0.5 * (d / warm[0] + g / warm[1]) - 1.0
            rows.append({"run": label, "updates": u, "dungeon": d, "generated": g, "score": score,
                         "success": min(ds, gs), "planner": planner})
    print(f"warm start: Dungeon {warm[0]:.1f}, generated {warm[1]:.1f}")
    print(f"{'run':<14}{'updates':>8}{'Dungeon':>10}{'generated':>11}{'score':>9}{'success':>9}")
    for r in sorted(rows, key=lambda r: (r["run"], r["updates"])):
        print(f"{r['run']:<14}{r['updates']:>8}{r['dungeon']:>10.1f}{r['generated']:>11.1f}"
              f"{100 * r['score']:>8.2f}%{100 * r['success']:>8.0f}%")
    for label in dict.fromkeys(r["run"] for r in rows):
        ok = [r for r in rows if r["run"] == label and r["success"] == 1.0]
        best = min(ok, key=lambda r: r["score"])
        print(f"candidate of {label}: {best['planner']} ({100 * best['score']:+.2f} %)")
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(sorted(rows, key=lambda r: (r["run"], r["updates"])))
    if args.out:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(6.4, 4))
        for label in dict.fromkeys(r["run"] for r in rows):
            pts = sorted((r["updates"], 100 * r["score"]) for r in rows if r["run"] == label)
            ax.plot(*zip(*pts, strict=True), marker="o", ms=3, label=label)
        ax.axhline(0.0, color="grey", lw=1,
                   label="warm start (compact)" if args.warm_planner == WARM else "warm start")
        ax.axhline(-3.0, color="grey", lw=1, ls="--", label="RL bar, -3 %")
        ax.set_xlabel(args.xlabel)
        ax.set_ylabel("path vs warm start, % (mean of 2 slices)")
        ax.set_title("Validation: 100 Dungeon + 200 generated maps")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.out, dpi=110)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
