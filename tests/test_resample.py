"""The large (metric) profile takes maps at any resolution: their ground truth is resampled,
conservatively, onto the profile's 0.4 m cells when the simulator is built."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from deepexplore.cli import main
from deepexplore.config import LARGE, SMALL, planning_cell
from deepexplore.maps import GridMap, MapError, load_map, save_ros_map
from deepexplore.planners import NearestFrontierPlanner, make_planner
from deepexplore.sim.episode import make_explorer, play_episode
from deepexplore.sim.explorer import fit_to_profile

TB3 = Path(__file__).resolve().parents[1].parent / "shared" / "maps" / "ros" / "tb3_sandbox.yaml"


def room_with_door(res: float = 0.1, door_top: float = 3.0) -> GridMap:
    """Two 8 m x 6 m rooms side by side, a 1 m door between them ``door_top`` m below the top
    edge, at ``res`` m/cell. At 3.0 m the door's fully free 0.4 m rows (3.2-4.0 m) hold one of
    the large profile's lattice lines (row 8; lines every 2 m from 1.2 m), so graph edges pass
    through it: a lattice line that misses a one-cell door never crosses it, at any resolution."""
    n = lambda m: int(round(m / res))  # noqa: E731
    h, w = n(6.0), n(16.0)
    free = np.zeros((h, w), dtype=bool)
    t = n(0.5)  # wall thickness
    free[t:h - t, t:w - t] = True
    free[:, n(8.0) - t // 2:n(8.0) + t // 2] = False  # dividing wall
    free[n(door_top):n(door_top + 1.0), n(8.0) - t:n(8.0) + t] = True  # the door, 1 m wide
    return GridMap(free=free, start=(n(3.0), n(3.0)), resolution=res, origin=(0.0, 0.0), name="room")


def _fine_cells_all_free(fine: GridMap, coarse: GridMap) -> bool:
    """Every coarse free cell: all fine cells overlapping it (positive area) are free and inside."""
    r, R = fine.resolution, coarse.resolution
    hc = coarse.height
    for row, col in zip(*np.nonzero(coarse.free), strict=True):
        # metric extent of the coarse cell (y up from the origin)
        x0 = coarse.origin[0] + col * R - fine.origin[0]
        y0 = coarse.origin[1] + (hc - 1 - row) * R - fine.origin[1]
        c0, c1 = math.floor(x0 / r + 1e-9), math.ceil((x0 + R) / r - 1e-9)
        u0, u1 = math.floor(y0 / r + 1e-9), math.ceil((y0 + R) / r - 1e-9)
        if c0 < 0 or u0 < 0 or c1 > fine.width or u1 > fine.height:
            return False
        rows = slice(fine.height - u1, fine.height - u0)  # image rows of y cells u0..u1
        if not fine.free[rows, c0:c1].all():
            return False
    return True


def test_map_at_profile_resolution_is_untouched():
    m = load_map("office:0")
    assert m.resolution == LARGE.resolution
    assert fit_to_profile(m, LARGE) is m
    sim = make_explorer(m, LARGE)
    assert sim.map is m and sim.map.free is m.free


def test_small_profile_takes_any_map_unchanged():
    m = room_with_door(0.1)
    assert fit_to_profile(m, SMALL) is m


COARSE = LARGE.with_(planning_cell=0.4)  # the profile's own 0.4 m cells, whatever the map


def test_planning_cell_is_chosen_from_the_map_and_the_robot():
    """Lengths stay in metres; the cell is the coarsest multiple of the map's cell up to half
    the robot's radius (0.1 m for 0.2 m), never finer than the map and never above 0.4 m."""
    assert planning_cell(0.05, 0.2, 0.4) == pytest.approx(0.1)
    assert planning_cell(0.03, 0.2, 0.4) == pytest.approx(0.09)
    assert planning_cell(0.04491, 0.2, 0.4) == pytest.approx(0.08982)
    assert planning_cell(0.4, 0.2, 0.4) == 0.4 and planning_cell(0.2, 0.2, 0.4) == 0.2
    assert planning_cell(0.05, 1.0, 0.4) == pytest.approx(0.4) and planning_cell(0.05, 0.0, 0.4) == pytest.approx(0.4)
    fine = LARGE.for_map(0.05)
    assert fine.resolution == pytest.approx(0.1) and LARGE.for_map(0.4) is LARGE
    for key in ("sensor_range", "node_spacing", "sparse_radius", "utility_margin", "coord_scale"):
        assert getattr(fine, key) * fine.resolution == pytest.approx(getattr(LARGE, key) * LARGE.resolution)
    assert fine.num_rays >= 4 * LARGE.num_rays and fine.utility_threshold == 4 * LARGE.utility_threshold
    assert fine.for_map(0.05) == fine  # idempotent: a simulator and the engine agree on it
    assert LARGE.with_(planning_cell=0.2).for_map(0.05).resolution == pytest.approx(0.2)
    with pytest.raises(ValueError, match="planning_cell"):
        LARGE.with_(planning_cell=-1.0)
    sim = make_explorer(room_with_door(0.1), LARGE)
    assert sim.map.resolution == 0.1 and sim.config.resolution == 0.1


def test_fine_map_is_resampled_and_explored():
    fine = room_with_door(0.1)
    coarse = fit_to_profile(fine, COARSE)
    assert coarse.resolution == 0.4 and coarse.meta["resampled_from"] == 0.1
    assert coarse.shape == (15, 40) and tuple(coarse.origin) == (0.0, 0.0)
    assert coarse.free[coarse.start[1], coarse.start[0]]
    assert _fine_cells_all_free(fine, coarse)
    sim = make_explorer(fine, COARSE)
    assert sim.map.resolution == 0.4
    result = play_episode(sim, make_planner("nearest"), fallback=NearestFrontierPlanner())
    assert result.success and result.explored > 0.95
    # both rooms were reached through the door
    xs = [p[0] for p in sim.trajectory]
    assert min(xs) < 20 < max(xs)


@pytest.mark.parametrize("seed", range(6))
def test_resampling_never_opens_a_wall(seed):
    rng = np.random.default_rng(seed)
    res = float(rng.choice([0.05, 0.1, 0.13, 0.25, 0.3]))
    h, w = rng.integers(20, 80, size=2)
    free = rng.random((h, w)) > 0.08
    free[h // 2, w // 2] = True
    origin = (float(rng.uniform(-5, 5)), float(rng.uniform(-5, 5)))
    fine = GridMap(free=free, start=(w // 2, h // 2), resolution=res, origin=origin, name="noise")
    try:
        coarse = fit_to_profile(fine, COARSE)
    except MapError as e:  # a start with no free coarse cell nearby is a refusal, never a wall opened
        assert "--start" in str(e)
        return
    assert tuple(coarse.origin) == origin
    assert _fine_cells_all_free(fine, coarse)


def test_start_moves_to_nearest_free_cell_or_is_refused():
    fine = room_with_door(0.1)
    free = fine.free.copy()
    # a start in a 0.3 m pocket next to the wall: its coarse cell is not free, one nearby is
    near = GridMap(free=free, start=(5, 5), resolution=0.1, origin=(0.0, 0.0), name="room")
    c = fit_to_profile(near, COARSE)
    assert c.free[c.start[1], c.start[0]]
    assert math.dist(((c.start[0] + 0.5) * 0.4, (c.start[1] + 0.5) * 0.4), (0.55, 0.55)) <= 1.0
    # a free pocket 2 m from any open space: refused, naming the start and --start
    free = np.zeros((60, 60), dtype=bool)
    free[30, 30] = True
    free[:, 55:] = True
    lone = GridMap(free=free, start=(30, 30), resolution=0.1, origin=(0.0, 0.0), name="lone")
    with pytest.raises(MapError, match=r"start \(30, 30\).*--start"):
        fit_to_profile(lone, COARSE)


def test_pixel_maps_still_refused_by_the_large_profile():
    with pytest.raises(MapError, match="0.4 m cells"):
        fit_to_profile(load_map("generated:0"), LARGE)


def test_explore_cli_resamples_a_saved_ros_map(tmp_path, capsys):
    path = tmp_path / "room.yaml"
    save_ros_map(room_with_door(0.1), path)
    rc = main(["explore", "--map", str(path), "--planner", "nearest"])  # a metric map: the large profile
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "(160 x 60 cells)" in out and "planning on" not in out  # 0.1 m is already the planning cell
    assert "motion        engine" in out and "(done)" in out


def test_explore_cli_no_resample_line_at_profile_resolution(capsys):
    rc = main(["explore", "--profile", "large", "--map", "office:0", "--planner", "nearest", "--max-steps", "2"])
    assert rc in (0, 1) and "resampled" not in capsys.readouterr().out


@pytest.mark.skipif(not TB3.exists(), reason="shared/maps/ros/tb3_sandbox.yaml not available")
def test_explore_tb3_sandbox_at_005(capsys):
    rc = main(["explore", "--map", str(TB3), "--start", "191,191", "--planner", "nearest"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "planning on   0.1 m cells (the map's 0.05 m resampled" in out and "(384 x 384 cells)" in out
    explored = float(out.split("explored")[1].split("%")[0])
    assert explored >= 99
