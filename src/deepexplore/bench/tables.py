"""The benchmark's printed tables: the summary rows as Table I (discrete) or Table II (continuous),
with a note under it for episodes that could not run, and the coverage table (distance driven until
each share of ``COVERAGE_MARKS`` was explored); the numbers come from :mod:`deepexplore.bench.summary`.
"""

from __future__ import annotations

import numpy as np

from deepexplore.bench.summary import COVERAGE_MARKS, coverage_curves, is_continuous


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
