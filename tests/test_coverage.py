"""Coverage curves: the explored share against the distance driven, per episode and per planner."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from deepexplore.bench import coverage_curves, format_coverage_table, plot_coverage
from deepexplore.cli import main
from deepexplore.config import SMALL
from deepexplore.maps import generate_dungeon, load_map
from deepexplore.planners.nearest import NearestFrontierPlanner
from deepexplore.sim.continuous import ContinuousExplorer
from deepexplore.sim.episode import CoverageCurve, make_explorer, play_episode

# A small Dungeon with a spaced lattice and a fast robot: a continuous episode in a second.
SPACED = SMALL.with_(node_spacing=8.0, k_neighbors=9, robot_speed=10.0)


def check_curve(rec: dict, distance_key: str) -> np.ndarray:
    """The record's curve: starts before any driving, grows in both columns, ends at the record."""
    curve = np.asarray(rec["coverage"], dtype=float)
    assert curve.ndim == 2 and curve.shape[1] == 2 and len(curve) >= 3
    assert curve[0, 0] == 0.0 and 0.0 < curve[0, 1] < rec["explored"]  # the first scan, at the start
    assert (np.diff(curve, axis=0) >= 0).all()
    assert curve[-1, 0] == pytest.approx(rec[distance_key], abs=0.01)
    assert curve[-1, 1] == pytest.approx(rec["explored"], abs=1e-5)
    return curve


def test_discrete_episode_keeps_a_thinned_curve_in_cells():
    sim = make_explorer(load_map("generated:1"), SMALL)
    rec = play_episode(sim, NearestFrontierPlanner(), fallback=NearestFrontierPlanner()).record()
    curve = check_curve(rec, "distance")
    # Thinned: every kept point but the last adds at least the step (0.5 %) to its predecessor,
    # so far fewer points than decisions.
    assert (np.diff(curve[:-1, 1]) >= 0.005 - 1e-5).all()
    assert len(curve) < rec["steps"]


def test_continuous_episode_keeps_its_curve_in_metres():
    sim = ContinuousExplorer(generate_dungeon(3, width=320, height=240, block=16, room_count=(3, 4)), SPACED)
    rec = play_episode(sim, NearestFrontierPlanner(), fallback=NearestFrontierPlanner()).record()
    assert rec["success"]
    check_curve(rec, "distance_m")


def test_curve_keeps_start_and_end_and_skips_small_gains():
    class FakeSim:
        travel_distance, explored_ratio = 0.0, 0.1

    sim, curve = FakeSim(), CoverageCurve(step=0.05)
    for d, e in [(0, 0.1), (5, 0.12), (9, 0.16), (12, 0.2), (20, 0.2)]:
        sim.travel_distance, sim.explored_ratio = d, e
        curve.add(sim)
    assert curve.finish(sim) == [(0.0, 0.1), (9.0, 0.16), (20.0, 0.2)]
    assert curve.finish(sim) == [(0.0, 0.1), (9.0, 0.16), (20.0, 0.2)]  # the end is not doubled


def records():
    """Two planners on two maps, hand-made: "fast" explores early, "slow" late; one error record."""
    def ran(map_, planner, curve):
        return {"map": map_, "planner": planner, "success": True, "distance": float(curve[-1][0]), "coverage": curve}

    return [ran("a", "fast", [[0, 0.2], [4, 0.9], [10, 1.0]]), ran("b", "fast", [[0, 0.2], [6, 0.8], [20, 1.0]]),
            ran("a", "slow", [[0, 0.2], [10, 0.5], [12, 0.7]]),
            {"map": "b", "planner": "slow", "success": False, "end_reason": "error: boom"}]


def test_coverage_curves_average_step_functions_held_after_the_end():
    curves = coverage_curves(records(), grid_points=21)  # a grid point at every whole distance 0..20
    fast, slow = curves["fast"], curves["slow"]
    assert fast["episodes"] == 2 and slow["episodes"] == 1  # the error record has no curve
    assert fast["distance"][4] == 4.0
    assert fast["mean"][4] == pytest.approx((0.9 + 0.2) / 2)  # map b has not reached its 6 m point
    assert fast["mean"][6] == pytest.approx((0.9 + 0.8) / 2)
    assert fast["mean"][15] == pytest.approx((1.0 + 0.8) / 2)  # map a ended at 10 and holds 1.0
    assert fast["mean"][20] == pytest.approx(1.0)
    assert fast["end"] == 15.0 and slow["end"] == 12.0
    # First distance at which each share was reached, averaged; None where an episode never did.
    assert fast["to"][0.5] == pytest.approx((4 + 6) / 2)
    assert fast["to"][0.9] == pytest.approx((4 + 20) / 2)
    assert slow["to"][0.5] == 10.0 and slow["to"][0.8] is None


def test_coverage_table_and_figure(tmp_path):
    table = format_coverage_table(records())
    lines = table.splitlines()
    assert "distance driven (cells)" in lines[0]
    fast = next(line for line in lines if line.startswith("fast")).split()
    slow = next(line for line in lines if line.startswith("slow")).split()
    assert fast == ["fast", "5.0", "5.0", "12.0", "15.0", "15.0", "2"]
    assert slow == ["slow", "10.0", "-", "-", "-", "12.0", "1"]
    out = tmp_path / "coverage.png"
    plot_coverage(records(), out)
    with Image.open(out) as im:
        assert im.format == "PNG" and im.size[0] > 400


def test_no_curve_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="no episode record has a coverage curve"):
        plot_coverage([r for r in records() if "coverage" not in r], tmp_path / "c.png")
    assert "no coverage curves" in format_coverage_table([])


def test_benchmark_coverage_flag(tmp_path, capsys):
    png, js = tmp_path / "cov.png", tmp_path / "r.json"
    rc = main(["benchmark", "--maps", "generated", "--n", "2", "--planners", "nearest,utility", "--workers", "1",
               "--coverage", str(png), "--json", str(js), "--csv", str(tmp_path / "r.csv")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "until the share of the reachable free area was explored" in out
    with Image.open(png) as im:
        assert im.format == "PNG"
    episodes = json.loads(js.read_text())["episodes"]
    assert all(len(e["coverage"]) >= 3 for e in episodes)  # with --coverage the JSON keeps the curves ...
    assert "coverage" not in (tmp_path / "r.csv").read_text().splitlines()[0]  # ... the CSV does not
    # The table's "to the end" column is each planner's mean distance.
    for e in episodes:
        assert e["coverage"][-1][0] == pytest.approx(e["distance"], abs=0.01)


def test_json_keeps_curves_only_with_coverage(tmp_path, capsys):
    js = tmp_path / "r.json"
    assert main(["benchmark", "--maps", "generated", "--n", "1", "--planners", "nearest", "--json", str(js)]) == 0
    assert "until the share" not in capsys.readouterr().out
    assert "coverage" not in json.loads(js.read_text())["episodes"][0]
