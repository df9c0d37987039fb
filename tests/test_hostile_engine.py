"""Issue 35 (round 2 of hostile inputs), the robot engine: bad poses and stamps give a ``stuck``
plan (never an exception, never a progress timeout that cannot fire), a free_fraction near 0
still needs known-free area, sizes (robot radius, planning cell, planning grid) refused from the
numbers before anything is allocated, and ``plan`` on a tiny or empty map answered by the engine."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from _capped import run_capped
from deepexplore.online.engine import EngineConfig, ExplorationEngine
from deepexplore.online.grid_sync import MAX_PLANNING_CELLS
from deepexplore.sensing.belief import FREE, OCCUPIED, UNKNOWN
from deepexplore.sensing.occupancy import GridError, OccupancyGrid, PlanningFrame, planning_belief, resample


def room_grid(size: int = 200, known: int = 40, resolution: float = 0.05) -> OccupancyGrid:
    """A ``size`` x ``size`` unknown grid with a ``known`` x ``known`` free patch in the middle."""
    data = np.full((size, size), -1, dtype=np.int8)
    a = (size - known) // 2
    data[a:a + known, a:a + known] = 0
    return OccupancyGrid(data, resolution)


CENTRE = (5.0, 5.0)  # metres: the middle of room_grid()


# ------------------------------------------------------------ poses and stamps
@pytest.mark.parametrize("pose", [(1e308, -1e308), (-1e308, 1e308), (1e20, 0.0), (5.0, 1e300), (-5e3, 5.0)])
def test_a_pose_far_off_the_map_is_stuck_not_an_overflow(pose):
    """(1e308, -1e308) raised OverflowError; the docs say poses never raise."""
    plan = ExplorationEngine().update(room_grid(), pose)
    assert plan.status == "stuck" and "outside the map" in plan.reason


@pytest.mark.parametrize("stamp", [math.nan, math.inf, -math.inf, "soon", True, [1.0]])
def test_a_stamp_that_is_no_finite_time_is_stuck(stamp):
    plan = ExplorationEngine().update(room_grid(), CENTRE, stamp=stamp)
    assert plan.status == "stuck" and "is not a finite time in seconds" in plan.reason


def test_a_nan_stamp_cannot_keep_the_progress_timeout_from_firing():
    """stamp=nan made ``now - since`` NaN, so a goal never timed out. A robot that does not move:
    its goal is blacklisted once finite stamps pass progress_timeout, NaN updates between or not."""
    engine = ExplorationEngine(EngineConfig(progress_timeout=5.0))
    grid = room_grid()
    first = engine.update(grid, CENTRE, stamp=0.0)
    assert first.status == "exploring"
    assert engine.update(grid, CENTRE, stamp=math.nan).status == "stuck"
    engine.update(grid, CENTRE, stamp=3.0)
    assert engine.update(grid, CENTRE, stamp=math.nan).status == "stuck"
    engine.update(grid, CENTRE, stamp=10.0)
    assert engine.stats["blacklisted"] >= 1
    assert engine.blacklist_m and math.dist(engine.blacklist_m[0], first.goal) < 1e-6


# ------------------------------------------------------------ free_fraction
def test_a_tiny_free_fraction_still_needs_known_free_area():
    """free_fraction=1e-9 made every unknown cell free: 'done' after 1 m^2 of a 100 m^2 floor."""
    grid = room_grid()
    for fraction in (1e-9, 1e-300, 0.5, 1.0):
        engine = ExplorationEngine(EngineConfig(free_fraction=fraction))
        plan = engine.update(grid, CENTRE)
        assert plan.status == "exploring", (fraction, plan.reason)
        free_m2 = (engine.state.belief == FREE).sum() * engine.frame.resolution ** 2
        assert free_m2 <= (40 * 0.05 + 2 * engine.frame.resolution) ** 2 + 1e-9, (fraction, free_m2)



@pytest.mark.parametrize("fraction", [1e-300, 1e-12, 1e-9, 2e-9, 1e-6, 0.5, 1.0])
def test_the_resampler_never_frees_a_cell_with_no_known_free_area(fraction):
    """The kernel's own rule, not an engine-side floor: free needs a known-free share above zero
    and at least free_fraction (less 1e-9 of rounding). 0.1 m fine cells on 0.4 m planning
    cells: planning column 0 holds no known-free fine cell, column 1 one (1/16 of its area),
    column 2 all 16, column 3 one occupied among free ones."""
    data = np.full((4, 16), -1, dtype=np.int8)
    data[0, 4] = 0
    data[:, 8:16] = 0
    data[2, 13] = 100
    grid = OccupancyGrid(data, 0.1)
    frame = PlanningFrame((0.0, 0.0), 0.4, (1, 4))
    for belief in (resample(grid, frame, fraction), planning_belief(grid, frame, fraction, 0.0)):
        assert belief[0, 0] == UNKNOWN, fraction
        assert belief[0, 1] == (FREE if fraction <= 1 / 16 + 1e-12 else UNKNOWN), fraction
        assert belief[0, 2] == FREE and belief[0, 3] == OCCUPIED, fraction
    # An all-unknown grid stays unknown at any threshold; before, free_fraction <= 1e-9 freed it all.
    unknown = OccupancyGrid(np.full((8, 8), -1, dtype=np.int8), 0.1)
    assert (resample(unknown, PlanningFrame((0.0, 0.0), 0.4, (2, 2)), fraction) == UNKNOWN).all()

# ------------------------------------------------------------ settings: types and bounds
@pytest.mark.parametrize("kwargs, fragment", [
    ({"free_fraction": "0.5"}, "free_fraction must be a number in (0, 1]"),
    ({"free_fraction": True}, "free_fraction must be a number in (0, 1]"),
    ({"free_fraction": math.nan}, "free_fraction must be a number in (0, 1]"),
    ({"free_fraction": 0.0}, "free_fraction must be a number in (0, 1]"),
    ({"robot_radius": True}, "robot_radius must be a finite number >= 0"),
    ({"robot_radius": 1e6}, "robot_radius must be at most MAX_ROBOT_RADIUS = 10 m"),
    ({"snap_radius": "1"}, "snap_radius must be a finite number >= 0"),
    ({"progress_timeout": True}, "progress_timeout must be > 0 seconds"),
    ({"planning_cell": 1e-9}, "from MIN_PLANNING_CELL = 0.01 m"),
    ({"planning_cell": 1e6}, "MAX_RESOLUTION = 2 m"),
    ({"planning_cell": True}, "planning_cell must be a finite length"),
    ({"planner": 3}, "planner must be a planner spec"),
    ({"profile": None}, "unknown profile None"),
])
def test_engine_settings_of_the_wrong_type_or_size_are_refused(kwargs, fragment):
    with pytest.raises(ValueError) as err:
        EngineConfig(**kwargs)
    assert fragment in str(err.value)


def test_engine_settings_at_their_bounds_still_build():
    EngineConfig(robot_radius=10.0, planning_cell=0.01, free_fraction=1e-9, progress_timeout=math.inf)
    EngineConfig(robot_radius=np.float64(0.3), planning_cell=2.0, free_fraction=np.float32(1.0))


def test_a_planning_grid_too_large_is_refused_before_it_is_allocated():
    """A 200 m x 200 m grid on 0.01 m planning cells is 4e8 cells (several GB); refused from the
    sizes, in a child under a memory cap."""
    out = run_capped("""
        import numpy as np
        from deepexplore.online.engine import EngineConfig, ExplorationEngine
        from deepexplore.sensing.occupancy import GridError, OccupancyGrid
        grid = OccupancyGrid(np.zeros((4000, 4000), np.int8), 0.05)
        try:
            ExplorationEngine(EngineConfig(planning_cell=0.01)).update(grid, (100.0, 100.0))
            print("PLANNED")
        except GridError as e:
            print("REFUSED", e)
    """)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("REFUSED") and f"MAX_PLANNING_CELLS = {MAX_PLANNING_CELLS:,}" in out.stdout


def test_an_inflation_too_wide_for_the_grid_is_refused():
    grid = OccupancyGrid(np.zeros((100, 100), np.int8), 0.01)  # 1 cm cells: a 10 m robot is 1000 cells
    with pytest.raises(GridError, match="MAX_INFLATION_CELLS = 500"):
        ExplorationEngine(EngineConfig(robot_radius=10.0, planning_cell=2.0)).update(grid, (0.5, 0.5))


def test_plan_with_a_robot_radius_in_millimetres_is_refused_with_rc_2(tmp_path):
    """plan --robot-radius 1e6: a MemoryError traceback and rc 1 ("stuck"); now rc 2 and the bound."""
    a = np.full((100, 100), 254, np.uint8)
    (tmp_path / "m.pgm").write_bytes(b"P5\n100 100\n255\n" + a.tobytes())
    (tmp_path / "m.yaml").write_text("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n")
    out = run_capped(f"""
        import sys
        from deepexplore.cli import main
        sys.exit(main(["plan", "--map", {str(tmp_path / "m.yaml")!r}, "--pose", "2.5,2.5",
                       "--robot-radius", "1e6"]))
    """)
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    assert "MAX_ROBOT_RADIUS" in out.stderr and "Traceback" not in out.stderr


def _pgm_map(folder, name: str, side: int, resolution: float) -> str:
    """A ``side`` x ``side`` all-free map_server map; the YAML's path."""
    (folder / f"{name}.pgm").write_bytes(f"P5\n{side} {side}\n255\n".encode() + bytes([254]) * side * side)
    (folder / f"{name}.yaml").write_text(f"image: {name}.pgm\nresolution: {resolution}\norigin: [0, 0, 0]\n")
    return str(folder / f"{name}.yaml")


def test_plan_refuses_a_planning_grid_or_an_inflation_over_its_bound_with_rc_2(tmp_path):
    """engine.update ran outside cmd_plan's try: a 120 m map on 0.01 m planning cells (1.5e8
    cells) or a 10 m robot on a 1 cm map gave a GridError traceback, rc 1. Now rc 2 and the limit,
    in a child under a memory cap (the check is from the sizes: a small file trips it)."""
    big = _pgm_map(tmp_path, "big", 60, 2.0)
    fine = _pgm_map(tmp_path, "fine", 100, 0.01)
    out = run_capped(f"""
        from deepexplore.cli import main
        print("RC", main(["plan", "--map", {big!r}, "--pose", "60,60", "--planning-cell", "0.01"]))
        print("RC", main(["plan", "--map", {fine!r}, "--pose", "0.5,0.5", "--robot-radius", "10",
                          "--planning-cell", "2"]))
    """)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["RC", "2", "RC", "2"], (out.stdout, out.stderr[-2000:])
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert lines[0].startswith("error: ") and f"MAX_PLANNING_CELLS = {MAX_PLANNING_CELLS:,}" in lines[0]
    assert lines[1].startswith("error: ") and "MAX_INFLATION_CELLS = 500" in lines[1]


def test_plan_interrupted_says_one_line_and_exits_130(tmp_path, monkeypatch, capsys):
    """plan + SIGINT: a KeyboardInterrupt traceback; now one line and rc 130."""
    from deepexplore.cli import main

    def interrupted(self, grid, pose, stamp=None):
        raise KeyboardInterrupt
    monkeypatch.setattr(ExplorationEngine, "update", interrupted)
    assert main(["plan", "--map", _pgm_map(tmp_path, "m", 40, 0.05), "--pose", "1,1"]) == 130
    err = capsys.readouterr().err
    assert err.strip().splitlines() == ["interrupted: no plan"]



def _filled_map(folder, name: str, side: int, value: int, resolution: float = 0.05) -> str:
    """A ``side`` x ``side`` map_server map of one pixel ``value`` (254 free, 0 occupied, 205
    unknown in trinary mode); the YAML's path."""
    (folder / f"{name}.pgm").write_bytes(f"P5\n{side} {side}\n255\n".encode() + bytes([value]) * side * side)
    (folder / f"{name}.yaml").write_text(f"image: {name}.pgm\nresolution: {resolution}\norigin: [0, 0, 0]\n")
    return str(folder / f"{name}.yaml")


def test_plan_on_a_map_smaller_than_min_side_gives_the_engines_answer(tmp_path, capsys):
    """plan --map on a 10 x 10 map was refused (rc 2) by the ground-truth loader's 16-cell minimum,
    which is about simulated maps; a robot's map just begun is that small. Now the engine answers."""
    from deepexplore.cli import main
    from deepexplore.maps import MapError
    from deepexplore.maps.loaders import MIN_SIDE, load_ros_map

    path = _filled_map(tmp_path, "small", 10, 254)
    assert 10 < MIN_SIDE
    assert main(["plan", "--map", path, "--pose", "0.2,0.2", "--planner", "nearest", "--json"]) == 0
    out, err = capsys.readouterr()
    plan = json.loads(out)
    assert plan["status"] == "exploring" and plan["waypoint"] is not None, plan
    assert "error" not in err and "note:" not in err
    with pytest.raises(MapError, match="at least 16 cells"):  # as ground truth (explore) it is still refused
        load_ros_map(path)


@pytest.mark.parametrize("side", [40, 10])
@pytest.mark.parametrize("value, what", [(0, "occupied"), (205, "unknown")])
def test_plan_on_a_map_with_no_free_cell_is_stuck_with_a_note_naming_the_fix(tmp_path, capsys, side, value, what):
    """plan --map on a map with no free cell was refused (rc 2) by the ground-truth loader. A robot's
    map before SLAM marked anything reads so; now the engine's own answer (stuck, rc 1, its reason)
    with one note on stderr saying the map has no free cell and which YAML keys to check."""
    from deepexplore.cli import main

    path = _filled_map(tmp_path, f"{what}{side}", side, value)
    assert main(["plan", "--map", path, "--pose", "0.2,0.2", "--planner", "nearest"]) == 1
    out, err = capsys.readouterr()
    assert out.startswith("status        stuck") and "no free cell lies within snap_radius" in out, out
    reason = "in an (inflated) obstacle" if what == "occupied" else "on unknown cells"
    assert reason in out
    assert err.strip().splitlines() == [
        f"note: {path} has no free cell ({side} x {side} cells read as occupied or unknown), so no pose can be "
        "planned from; if its image does show free space, check negate, free_thresh and mode in the YAML"]


def test_plan_still_refuses_a_bad_map_yaml_with_rc_2(tmp_path, capsys):
    """What the loader refuses for any map still is refused: a YAML key out of range, a missing image."""
    from deepexplore.cli import main

    _filled_map(tmp_path, "m", 10, 254)
    (tmp_path / "bad.yaml").write_text("image: m.pgm\nresolution: 0.05\nnegate: 3\n")
    (tmp_path / "gone.yaml").write_text("image: nothing.pgm\nresolution: 0.05\n")
    assert main(["plan", "--map", str(tmp_path / "bad.yaml"), "--pose", "0.2,0.2"]) == 2
    assert "negate = 3 must be 0 or 1" in capsys.readouterr().err
    assert main(["plan", "--map", str(tmp_path / "gone.yaml"), "--pose", "0.2,0.2"]) == 2
    assert "which does not exist" in capsys.readouterr().err


# ------------------------------------------------------------ a robot that does not move
def test_an_engine_whose_robot_never_moves_is_stuck_not_done():
    """The same pose, stamps 0..600 s, frontiers left: every goal was blacklisted by the progress
    timeout because the robot never moved, and the engine said done ("152 blacklisted") after
    180 s. That is a robot that does not drive, not an explored map: stuck, saying so."""
    engine = ExplorationEngine()
    grid = room_grid()
    statuses = [engine.update(grid, CENTRE, stamp=float(t)) for t in range(601)]
    assert "done" not in {p.status for p in statuses}
    last = statuses[-1]
    assert last.status == "stuck" and last.waypoint is None, last.reason
    assert "the robot made no progress towards any goal" in last.reason
    assert "reachable frontier cells are left" in last.reason and engine.stats["blacklisted"] >= 1


def test_a_robot_that_stops_after_driving_a_while_is_stuck_too():
    """It drives to its waypoints for 20 s (the grid never changes, so each goal it reaches is given
    up after ARRIVED_S), then stands still: the goals it does not drive to are blacklisted and the
    engine ends stuck, not done."""
    engine = ExplorationEngine()
    grid = room_grid()
    pose, plan = CENTRE, None
    for t in range(601):
        plan = engine.update(grid, pose, stamp=float(t))
        assert plan.status != "done", (t, plan.reason)
        if t < 20 and plan.waypoint is not None:
            pose = plan.waypoint
    assert math.dist(pose, CENTRE) > 0.5
    assert plan.status == "stuck" and "the robot made no progress towards any goal" in plan.reason


def test_done_still_means_no_reachable_frontier():
    """A closed, fully known room is done at once; a robot that stands still there is not stuck."""
    data = np.full((60, 60), 100, dtype=np.int8)
    data[5:55, 5:55] = 0
    grid = OccupancyGrid(data, 0.05)
    engine = ExplorationEngine()
    for t in (0.0, 100.0, 1000.0):
        plan = engine.update(grid, (1.5, 1.5), stamp=t)
        assert plan.status == "done" and "no reachable frontier left" in plan.reason, plan.reason
