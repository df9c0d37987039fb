"""Tests for the command line: ``deepexplore explore`` and ``deepexplore benchmark``."""

from __future__ import annotations

import csv
import json

import pytest
from PIL import Image

from deepexplore.cli import main


@pytest.mark.slow  # ~7-8 s end to end (.ci/run runs -m slow)
def test_explore_writes_png_and_gif(tmp_path, capsys):
    png, gif = tmp_path / "run.png", tmp_path / "run.gif"
    rc = main(["explore", "--map", "generated:1", "--planner", "nearest", "--png", str(png), "--gif", str(gif)])
    out = capsys.readouterr().out
    assert rc == 0
    for word in ("path length", "steps", "explored", "planning ms", "median", "p95"):
        assert word in out
    assert "done" in out
    with Image.open(png) as im:
        im.verify()
    with Image.open(png) as im:
        assert im.format == "PNG" and im.size == (640, 480) and im.mode == "RGB"
    with Image.open(gif) as im:
        assert im.format == "GIF" and im.size == (640, 480)
        assert im.n_frames > 10
    # The metrics printed are the episode's: steps and frames agree (start frame + one per step).
    steps = int(next(line.split()[1] for line in out.splitlines() if line.startswith("steps")))
    with Image.open(gif) as im:
        assert im.n_frames == steps + 1


def test_explore_max_steps_not_done(capsys):
    rc = main(["explore", "--map", "generated:1", "--planner", "nearest", "--max-steps", "3"])
    out = capsys.readouterr().out
    assert rc == 1
    assert "NOT done" in out and "max_steps" in out


@pytest.mark.slow  # an end-to-end run of ~10 s (.ci/run runs -m slow)
def test_explore_large_profile_drives_continuously(tmp_path, capsys):
    """``--motion continuous`` explores in the simulator's continuous motion (Table II units);
    a metric map with no flag runs through the robot engine, pictures included; ``--motion
    discrete`` still decides on arrival."""
    office = "office:5:width_m=40,height_m=30"
    gif, png = tmp_path / "engine.gif", tmp_path / "engine.png"
    rc = main(["explore", "--map", office, "--planner", "nearest", "--gif", str(gif), "--png", str(png)])
    out = capsys.readouterr().out
    assert rc == 0 and "motion        engine" in out and "(done)" in out
    fields = {line[:14].strip(): line[14:] for line in out.splitlines()}
    decisions = int(fields["decisions"].split()[0])
    with Image.open(gif) as im, Image.open(png) as final:
        assert im.size == final.size == (400, 300)  # the 0.4 m planning grid at the default scale
        assert decisions // 2 < im.n_frames <= decisions + 1
    gif = tmp_path / "run.gif"
    rc = main(["explore", "--profile", "large", "--motion", "continuous", "--map", office, "--planner", "nearest",
               "--gif", str(gif)])
    out = capsys.readouterr().out
    assert rc == 0 and "motion        continuous (2 m/s, replanning every 0.8 s)" in out
    fields = {line[:14].strip(): line[14:] for line in out.splitlines()}
    metres, seconds = float(fields["path length"].split()[0]), float(fields["makespan"].split()[0])
    assert fields["path length"].endswith(" m (at 99 % of the reachable area known)")
    assert "m²" in fields["explored"] and "(done)" in fields["explored"]
    assert seconds >= metres / 2.0  # at 2 m/s, plus waiting for plans
    replans = int(fields["decisions"].split()[0])
    with Image.open(gif) as im:
        assert im.size == (400, 300)  # 100 x 75 cells drawn at the default scale, 4
        # The start, then a frame per replanning tick (the GIF writer merges identical ones).
        assert replans > 20 and replans // 2 < im.n_frames <= replans + 2

    png = tmp_path / "run.png"
    rc = main(["explore", "--profile", "large", "--motion", "continuous", "--map", office, "--planner", "nearest",
               "--max-steps", "3", "--png", str(png), "--scale", "2"])
    out = capsys.readouterr().out
    assert rc == 1 and "NOT done: max_time" in out
    with Image.open(png) as im:
        assert im.size == (200, 150)
    assert main(["explore", "--map", office, "--profile", "large", "--planner", "nearest", "--scale", "0"]) == 2
    assert "--scale must be a positive integer" in capsys.readouterr().err
    rc = main(["explore", "--profile", "large", "--motion", "discrete", "--map", office, "--planner", "nearest"])
    out = capsys.readouterr().out
    assert rc == 0 and "steps" in out and "cells (" in out and "makespan" not in out


def test_benchmark_outputs(tmp_path, capsys):
    c, j, p = tmp_path / "r.csv", tmp_path / "r.json", tmp_path / "r.png"
    rc = main(["benchmark", "--maps", "generated", "--n", "2", "--planners", "nearest,utility",
               "--csv", str(c), "--json", str(j), "--plot", str(p)])
    out = capsys.readouterr().out
    assert rc == 0
    assert "nearest" in out and "utility" in out
    with c.open() as f:
        rows = list(csv.DictReader(f))
    cols = ["map", "planner", "distance", "steps", "explored", "success", "planning_ms_median"]
    assert list(rows[0])[: len(cols)] == cols
    assert len(rows) == 4
    assert sorted((r["map"], r["planner"]) for r in rows) == [
        ("generated:0", "nearest"), ("generated:0", "utility"),
        ("generated:1", "nearest"), ("generated:1", "utility")]
    for r in rows:
        assert float(r["distance"]) > 0 and int(r["steps"]) > 0
        assert r["success"] == "True" and 0.9 < float(r["explored"]) <= 1.0
        assert float(r["planning_ms_median"]) >= 0
    data = json.loads(j.read_text())
    assert len(data["episodes"]) == 4
    assert {s["planner"] for s in data["summary"]} == {"nearest", "utility"}
    with Image.open(p) as im:
        im.verify()
    with Image.open(p) as im:
        assert im.format == "PNG"


@pytest.mark.parametrize("spec,fragment", [
    ("generated:abc", "not an integer"),
    ("nowhere/missing.png", "missing.png"),
    ("map.txt", "accepted forms"),
])
def test_explore_bad_map_spec(spec, fragment, capsys):
    rc = main(["explore", "--map", spec, "--planner", "nearest"])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("error:")
    assert fragment in err
    assert spec in err or fragment in err


def test_benchmark_bad_maps(capsys, tmp_path):
    rc = main(["benchmark", "--maps", str(tmp_path / "nope"), "--n", "2", "--planners", "nearest"])
    err = capsys.readouterr().err
    assert rc == 2 and "nope" in err
    rc = main(["benchmark", "--maps", str(tmp_path), "--n", "2", "--planners", "nearest"])
    err = capsys.readouterr().err
    assert rc == 2 and "no .png/.yaml/.yml map" in err


def test_benchmark_bad_planner(capsys):
    rc = main(["benchmark", "--maps", "generated", "--n", "1", "--planners", "nearest,bogus"])
    err = capsys.readouterr().err
    assert rc == 2 and "bogus" in err and "nearest" in err


def test_benchmark_planner_specs_are_separate_rows(tmp_path, capsys):
    j = tmp_path / "r.json"
    rc = main(["benchmark", "--maps", "generated", "--n", "2", "--planners",
               "utility,utility:potential_scale=1.5", "--json", str(j)])
    assert rc == 0
    data = json.loads(j.read_text())
    assert [s["planner"] for s in data["summary"]] == ["utility", "utility:potential_scale=1.5"]
    assert len(data["episodes"]) == 4
    rc = main(["benchmark", "--maps", "generated", "--n", "1", "--planners", "utility:speed=2"])
    err = capsys.readouterr().err
    assert rc == 2 and "no setting speed" in err and "potential_scale" in err


def test_explore_bad_planner(capsys):
    rc = main(["explore", "--map", "generated:1", "--planner", "bogus"])
    err = capsys.readouterr().err
    assert rc == 2 and "bogus" in err and "utility" in err


@pytest.mark.parametrize("start", ["320;240", "320", "a,b", "1,2,3"])
def test_explore_bad_start_format(start, capsys):
    rc = main(["explore", "--map", "generated:1", "--planner", "nearest", f"--start={start}"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "--start must be X,Y" in err and repr(start) in err


def test_explore_start_in_wall(capsys):
    rc = main(["explore", "--map", "generated:1", "--planner", "nearest", "--start", "0,0"])
    err = capsys.readouterr().err
    assert rc == 2 and "wall" in err


def test_explore_start_override(capsys):
    import numpy as np

    from deepexplore.maps import generate_dungeon

    gm = generate_dungeon(1)
    ys, xs = np.nonzero(gm.free)
    x, y = int(xs[len(xs) // 2]), int(ys[len(ys) // 2])
    rc = main(["explore", "--map", "generated:1", "--planner", "nearest", "--start", f"{x},{y}",
               "--max-steps", "2"])
    capsys.readouterr()
    assert rc == 1  # accepted (two steps do not finish a map)


def test_unknown_command_is_argparse_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["fly"])
    assert exc.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_checkpoint_flag_reaches_drl_specs_with_settings(tmp_path, capsys):
    """--checkpoint applies to drl:KEY=VALUE specs too (it was dropped for them)."""
    missing = tmp_path / "none.pt"
    assert main(["benchmark", "--planners", "drl:precision=fp32", "--maps", "generated:1", "--n", "1",
                 "--checkpoint", str(missing)]) == 2
    assert "none.pt" in capsys.readouterr().err
    assert main(["benchmark", "--planners", f"drl:checkpoint={tmp_path / 'a.pt'}", "--maps", "generated:1", "--n", "1",
                 "--checkpoint", str(missing)]) == 2
    assert "give it once" in capsys.readouterr().err
