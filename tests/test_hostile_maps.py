"""Issue 35 (round 2 of hostile inputs), mazes on the large profile: corridors that the robot's
0.2 m disc passes. At 0.6 m (2 x 0.2 m + 2 x 0.1 m, what the 0.1 m planning cell keeps open at
any offset) the planning grid keeps them and the run is explored whole; narrower ones (0.5 m)
close on the planning grid, and ``explore`` then reports the share of what the disc reaches on
the map's cells, not "100 %" of the near-empty area left, with a note naming the fix."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepexplore.cli import main
from deepexplore.config import LARGE
from deepexplore.maps.gridmap import GridMap
from deepexplore.sim.explorer import CLOSED_GAPS_SHARE, reach_areas

RESOLUTION = 0.05


def maze(n: int, corridor: int, wall: int, seed: int = 0) -> np.ndarray:
    """An ``n`` x ``n`` perfect maze (depth-first), free = True: corridors ``corridor`` cells wide
    between walls ``wall`` cells thick, on a map of 0.05 m cells."""
    rng = np.random.default_rng(seed)
    step = corridor + wall
    free = np.zeros((n * step + wall, n * step + wall), dtype=bool)

    def room(i: int, j: int) -> tuple[int, int]:
        y, x = wall + j * step, wall + i * step
        free[y:y + corridor, x:x + corridor] = True
        return y, x

    seen = np.zeros((n, n), dtype=bool)
    seen[0, 0] = True
    room(0, 0)
    stack = [(0, 0)]
    while stack:
        i, j = stack[-1]
        nxt = [(i + a, j + b) for a, b in ((1, 0), (-1, 0), (0, 1), (0, -1))
               if 0 <= i + a < n and 0 <= j + b < n and not seen[j + b, i + a]]
        if not nxt:
            stack.pop()
            continue
        a, b = nxt[rng.integers(len(nxt))]
        seen[b, a] = True
        room(a, b)
        y, x = wall + min(j, b) * step, wall + min(i, a) * step
        if a != i:
            free[y:y + corridor, x + corridor:x + step] = True
        else:
            free[y + corridor:y + step, x:x + corridor] = True
        stack.append((a, b))
    return free


def write_ros_map(folder, free: np.ndarray, name: str = "maze") -> str:
    """``free`` as a map_server YAML + PGM (254 free, 0 walls) of 0.05 m cells; the YAML's path."""
    h, w = free.shape
    img = np.where(free, 254, 0).astype(np.uint8)
    (folder / f"{name}.pgm").write_bytes(f"P5\n{w} {h}\n255\n".encode() + img.tobytes())
    (folder / f"{name}.yaml").write_text(f"image: {name}.pgm\nresolution: {RESOLUTION}\norigin: [0.0, 0.0, 0.0]\n"
                                         "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return str(folder / f"{name}.yaml")


def _explored_line(out: str) -> str:
    return next(line for line in out.splitlines() if line.startswith("explored"))


@pytest.mark.parametrize("wall", [1, 2, 3])
def test_a_maze_of_06_m_corridors_keeps_them_on_the_planning_grid(wall):
    """0.6 m corridors on 0.1 m planning cells, at both parities of the wall offset: the planning
    grid reaches most of what the disc does (nothing is closed)."""
    free = maze(6, corridor=12, wall=wall)
    g = GridMap(free=free, start=(wall + 6, wall + 6), resolution=RESOLUTION, origin=(0.0, 0.0), name="maze")
    areas = reach_areas(g, LARGE)
    assert areas.planning_cell == pytest.approx(0.1) and areas.robot_radius == pytest.approx(0.2)
    assert not areas.closed and areas.planning_m2 >= CLOSED_GAPS_SHARE * areas.disc_m2, areas


def test_explore_and_benchmark_on_a_06_m_maze_explore_it_whole(tmp_path, capsys):
    """The issue's row: 'explored 100 %, 4 m² (done)' with explored_disc 0.0008. Now the whole
    maze: the engine's run covers what the disc reaches, explore says so, and benchmark agrees."""
    (tmp_path / "maps").mkdir()
    path = write_ros_map(tmp_path / "maps", maze(6, corridor=12, wall=1))
    assert main(["explore", "--profile", "large", "--map", path, "--planner", "nearest"]) == 0
    out, err = capsys.readouterr()
    line = _explored_line(out)
    assert line.endswith("(done)") and "note:" not in err, (out, err)
    disc = float(line.split(";")[1].split("%")[0])
    assert disc >= 99.0, line
    m2 = float(line.split(",")[1].split("m²")[0])
    assert m2 >= 10.0, line  # the maze's ~12 m², not a pocket of it
    out_json = tmp_path / "b.json"
    assert main(["benchmark", "--profile", "large", "--maps", str(tmp_path / "maps"), "--n", "1",
                 "--planners", "nearest", "--json", str(out_json)]) == 0
    episode = json.loads(out_json.read_text())["episodes"][0]
    assert episode["success"] and episode["end_reason"] == "done", episode
    assert episode["explored_disc"] >= 0.99 and episode["explored"] >= 0.99, episode


def test_explore_on_a_maze_the_planning_grid_closes_reports_the_discs_share(tmp_path, capsys):
    """0.5 m corridors (the 0.4 m disc fits) at an odd offset close on the simulator's 0.1 m grid:
    its reachable area is a few m² by the start, and 'explored 100.00 % of reachable free space
    ... (done)' was printed after 2 m of driving. Now the headline is the share of what the disc
    reaches on the map's cells, not done, with a note on the closed gaps and the finer cell."""
    free = maze(16, corridor=10, wall=1)
    g = GridMap(free=free, start=(6, 6), resolution=RESOLUTION, origin=(0.0, 0.0), name="maze")
    areas = reach_areas(g, LARGE)
    assert areas.closed and areas.planning_m2 < 0.2 * areas.disc_m2, areas
    path = write_ros_map(tmp_path, free)
    assert main(["explore", "--profile", "large", "--map", path, "--planner", "nearest",
                 "--motion", "continuous"]) == 0
    out, err = capsys.readouterr()
    line = _explored_line(out)
    assert "of what a 0.2 m disc reaches on the map's cells" in line and "NOT done" in line, out
    assert float(line.split()[1]) < 50.0, line
    assert "of the planning grid, which closed gaps" in out
    note = err.strip().splitlines()[-1]
    assert note.startswith("note: the 0.1 m planning grid closes gaps that a 0.2 m disc passes"), err
    assert "--planning-cell 0.05" in note and "0.6 m may close" in note


def test_explore_through_the_engine_on_a_closed_maze_says_what_the_disc_reached(tmp_path, capsys):
    """The engine judges the disc's fit on the map's own cells and drives the 0.5 m corridors; the
    planning grid's area (the old headline's yardstick) is a pocket of them. The headline is the
    disc's share (done: the engine saw it all), with the note."""
    path = write_ros_map(tmp_path, maze(6, corridor=10, wall=1))
    assert main(["explore", "--profile", "large", "--map", path, "--planner", "nearest"]) == 0
    out, err = capsys.readouterr()
    line = _explored_line(out)
    assert "of what a 0.2 m disc reaches on the map's cells" in line and line.endswith("(done)"), out
    assert float(line.split()[1]) >= 99.0, line
    assert "note: the 0.1 m planning grid closes gaps" in err
