"""The statistics of a benchmark's records: per-planner summary rows (Table I's columns for
discrete episodes, Table II's for continuous ones, paired gains against a baseline planner, error
records counted apart) and the coverage curves averaged per planner on a common distance grid.
"""

from __future__ import annotations

import numpy as np

from deepexplore.bench.records import is_error

#: The explored shares at which ``coverage_curves`` notes the mean distance driven so far.
COVERAGE_MARKS = (0.5, 0.8, 0.9, 0.95)


def _paired_gain(rs: list[dict], base: dict[str, dict], key: str) -> float | None:
    """Mean of ``key`` over ``rs`` relative to the baseline's, on maps where both succeeded.

    Paired so that one failure (which runs to the cap) does not flatter anybody.
    """
    pairs = [(r[key], base[r["map"]][key]) for r in rs
             if r["map"] in base and r["success"] and base[r["map"]]["success"]]
    if not pairs:
        return None
    a, b = np.array(pairs, dtype=float).T
    return float(a.mean() / b.mean() - 1.0)


def is_continuous(records: list[dict]) -> bool:
    """Whether the records come from continuous-motion episodes (they carry a makespan)."""
    ran = [r for r in records if not is_error(r)]
    return bool(ran) and "makespan_s" in ran[0]


def _continuous_stats(rs: list[dict]) -> dict:
    """Table II's columns over the episodes that ran (NaN where none did)."""
    keys = ("distance_m", "makespan_s", "m2_per_m", "m2_per_s")
    if not rs:
        return {**{f"{k}_{s}": float("nan") for k in keys for s in ("mean", "std")},
                **{f"planning_ms_{s}": float("nan") for s in ("mean", "std", "median", "p95")},
                "steps": 0, "guard_fired_mean": float("nan"), "fallback_share": float("nan"),
                "explored_disc_mean": float("nan")}
    row = {}
    for key in keys:
        v = np.array([r[key] for r in rs], dtype=float)
        row[key + "_mean"], row[key + "_std"] = float(v.mean()), float(v.std())
    steps = np.concatenate([np.asarray(r["planning_ms"], dtype=float) for r in rs])
    row.update(planning_ms_mean=float(steps.mean()), planning_ms_std=float(steps.std()),
               planning_ms_median=float(np.median(steps)),
               planning_ms_p95=float(np.percentile(steps, 95)), steps=int(steps.size))
    guards = [[r.get(k) for k in ("guard_fired", "planner_guard_fired") if r.get(k) is not None] for r in rs]
    row["guard_fired_mean"] = float(np.mean([sum(g) for g in guards])) if all(guards) else float("nan")
    row.update(_decision_stats(rs))
    return row


def _decision_stats(rs: list[dict]) -> dict:
    """The share of decisions not made by the planner (rescue, guard, escape, grid fallback)
    over every decision of the episodes, and the mean disc coverage; NaN where not recorded."""
    counted = [r for r in rs if r.get("fallback_decisions") is not None and r.get("decisions")]
    share = (sum(r["fallback_decisions"] for r in counted) / sum(r["decisions"] for r in counted)
             if counted else float("nan"))
    disc = [r["explored_disc"] for r in rs if r.get("explored_disc") is not None]
    return {"fallback_share": float(share), "explored_disc_mean": float(np.mean(disc)) if disc else float("nan")}


def _discrete_stats(rs: list[dict]) -> dict:
    """Table I's columns over the episodes that ran (NaN where none did)."""
    if not rs:
        return dict.fromkeys(("distance_mean", "distance_std", "steps_mean", "planning_ms_median", "setup_ms_mean"),
                             float("nan"))
    d = np.array([r["distance"] for r in rs])
    return dict(distance_mean=float(d.mean()), distance_std=float(d.std()),
                steps_mean=float(np.mean([r["steps"] for r in rs])),
                planning_ms_median=float(np.median([r["planning_ms_median"] for r in rs])),
                setup_ms_mean=float(np.mean([r.get("setup_ms", 0.0) for r in rs])))


def summarize(records: list[dict], baseline: str | None = "nearest") -> list[dict]:
    """Per-planner summary rows, in first-seen planner order.

    Discrete records: mean ± std path length, success rate, steps, planning ms, setup time.
    Continuous records (Table II): mean ± std over episodes of distance (m), makespan (s),
    m^2/m and m^2/s; per-step planning time pooled over every step of every episode (mean,
    std, median, p95, in ms); guard firings per episode (the simulator's oscillation guard
    plus the planner's own loop guard, e.g. drl's). ``vs_<baseline>``: paired gain in
    distance (and, continuous, in makespan) against the baseline planner. Error records (an
    episode that could not run) count in ``episodes`` and as failures in ``success``, are
    left out of the other columns, and are counted in ``errors`` (present only when > 0).
    """
    planners = list(dict.fromkeys(r["planner"] for r in records))
    by = {p: [r for r in records if r["planner"] == p] for p in planners}
    base = {r["map"]: r for r in by.get(baseline, [])} if baseline else {}
    continuous = is_continuous(records)
    rows = []
    for p in planners:
        rs = by[p]
        ran = [r for r in rs if not is_error(r)]
        row: dict = {"planner": p, "episodes": len(rs), "success": float(np.mean([r["success"] for r in rs])),
                     "explored_mean": float(np.mean([r["explored"] for r in ran])) if ran else float("nan")}
        row.update(_continuous_stats(ran) if continuous else _discrete_stats(ran))
        gains = {"": "distance_m", "_makespan": "makespan_s"} if continuous else {"": "distance"}
        if base and p != baseline:
            for suffix, key in gains.items():
                g = _paired_gain(rs, base, key)
                if g is not None:
                    row[f"vs_{baseline}{suffix}"] = g
        if len(ran) < len(rs):
            row["errors"] = len(rs) - len(ran)
        rows.append(row)
    return rows


def coverage_curves(records: list[dict], grid_points: int = 200) -> dict[str, dict]:
    """Per planner, the explored share of its episodes on a common distance grid.

    Each episode's curve is a step function of the distance driven, held at its last share
    after the episode ended, so that a planner's mean at distance d covers every episode.
    Returns ``{planner: {"distance": (G,), "mean", "q25", "q75": (G,), "episodes": n,
    "end": mean final distance, "to": {share: mean distance when it was first reached}}}``
    for the shares of ``COVERAGE_MARKS`` (None where an episode never reached it); episodes
    without a curve (error records) are left out, and a planner with
    none is missing.
    """
    ran = [r for r in records if not is_error(r) and r.get("coverage")]
    if not ran:
        return {}
    longest = max(r["coverage"][-1][0] for r in ran)
    grid = np.linspace(0.0, longest, grid_points)
    out: dict[str, dict] = {}
    for planner in dict.fromkeys(r["planner"] for r in ran):
        rows, ends, reached = [], [], {m: [] for m in COVERAGE_MARKS}
        for r in ran:
            if r["planner"] != planner:
                continue
            d, e = np.asarray(r["coverage"], dtype=float).T
            rows.append(e[np.clip(np.searchsorted(d, grid, side="right") - 1, 0, None)])
            ends.append(d[-1])
            for m in COVERAGE_MARKS:
                reached[m].append(d[np.argmax(e >= m)] if (e >= m).any() else np.nan)
        shares = np.array(rows)
        to = {m: None if np.isnan(v).any() else float(np.mean(v)) for m, v in reached.items()}
        out[planner] = {"distance": grid, "mean": shares.mean(0), "q25": np.percentile(shares, 25, axis=0),
                        "q75": np.percentile(shares, 75, axis=0), "episodes": len(rows),
                        "end": float(np.mean(ends)), "to": to}
    return out
