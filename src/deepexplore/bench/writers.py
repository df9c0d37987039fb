"""The benchmark's output files of records: per-episode records as CSV (one row each, the per-step
lists left out) and the summary rows with the records as JSON (per-step planning times and coverage
curves where asked), both written atomically (:mod:`deepexplore.outputs`).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

from deepexplore.bench.records import is_error
from deepexplore.outputs import atomic_output, write_text_atomic

# Record keys holding per-step lists: left out of CSV; JSON leaves out the trajectories (tens
# of thousands of points) and, unless asked for (``per_step``), the per-step planning times
# (~40 KB per large-profile run; the records keep their median and p95) and the coverage
# curves (up to ~200 points an episode, see CoverageCurve).
LIST_KEYS = ("planning_ms", "trajectory", "coverage")
JSON_DROPPED = ("trajectory",)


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

