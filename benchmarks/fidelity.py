"""Fidelity check: our nearest-frontier planner vs the authors' simulator (shared/reference).

    python benchmarks/fidelity.py [--n 100] [--shared ../shared]

Runs `nearest` on training maps 1.png..N.png with both start rules (the marker's centre, our
default, and the paper code's 128th marker pixel, which the reference used) and prints the
mean path length against the reference table's, per rule, with completion counts.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
from pathlib import Path

import numpy as np

from deepexplore.maps import load_dungeon_png
from deepexplore.planners import make_planner
from deepexplore.sim import Explorer
from deepexplore.sim.episode import run_discrete_episode


def main() -> int:
    here = Path(__file__).resolve().parents[1]
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=100)
    p.add_argument("--shared", default=os.environ.get("DEEPEXPLORE_SHARED", str(here.parent / "shared")))
    args = p.parse_args()
    shared = Path(args.shared)
    ref_file = shared / "reference" / "nearest-frontier-train100.csv"
    if not ref_file.is_file():
        print(f"error: {ref_file} not found; pass --shared PATH to the shared folder", file=sys.stderr)
        return 2
    ref = {r["map"]: float(r["distance_px"]) for r in csv.DictReader(open(ref_file))}
    names = [f"{i}.png" for i in range(1, args.n + 1)]
    ref_mean = float(np.mean([ref[n] for n in names]))
    print(f"reference (authors' simulator, nearest frontier): mean {ref_mean:.1f} px on {len(names)} maps")
    print(f"{'start rule':<12} {'mean px':>9} {'std':>7} {'vs ref':>8} {'done':>6} {'per-map ratio min..max':>24}")
    for rule in ("paper", "centre"):
        d, done = [], 0
        for n in names:
            m = load_dungeon_png(shared / "maps" / "dungeon-train" / n, marker_rule=rule)
            r = run_discrete_episode(Explorer(m), make_planner("nearest"))
            d.append(r.distance_cells)
            done += r.success
        d = np.array(d)
        ratio = d / np.array([ref[n] for n in names])
        print(f"{rule:<12} {d.mean():>9.1f} {d.std():>7.1f} {100 * (d.mean() / ref_mean - 1):>+7.1f}% "
              f"{done:>3}/{len(names)} {ratio.min():>11.2f} .. {ratio.max():.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
