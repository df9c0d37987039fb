"""The benchmark's figures: a box plot of path length per planner (the paper's Fig. 6) and the
coverage figure (explored share against distance driven, with an enlarged last part), drawn with
matplotlib's Agg backend and written atomically (:mod:`deepexplore.outputs`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deepexplore.bench.summary import coverage_curves, is_continuous
from deepexplore.outputs import atomic_output

#: The explored share from which ``plot_coverage``'s second panel enlarges the curves.
COVERAGE_TAIL_FROM = 0.85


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
