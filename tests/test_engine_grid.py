"""The engine on grids as ROS delivers them: a float32 resolution (nav_msgs/OccupancyGrid's
``info.resolution``) and origins that move as a SLAM map grows."""

from __future__ import annotations

import numpy as np
import pytest

from deepexplore.online.engine import EngineConfig, ExplorationEngine
from deepexplore.online.grid_sync import _on_lattice, _sent_decimal
from deepexplore.sensing.occupancy import OccupancyGrid

FREE, OCC = 0, 100
#: 0.03 m as a ROS message carries it (float32): 0.029999999329447746.
R32 = float(np.float32(0.03))


def _hall(rows: int = 699, cols: int = 100) -> np.ndarray:
    """A 0.03 m hall, ROS row order (row 0 at the bottom), every cell known: walls left, right
    and at the top, and free down to the grid's bottom edge (a map cut off by its maker, as the
    warehouse's is: the world beyond the edge is no unknown space a robot could see)."""
    data = np.full((rows, cols), FREE, dtype=np.int8)
    data[:, :2] = data[:, -2:] = OCC
    data[-2:, :] = OCC
    return data


@pytest.mark.parametrize("resolution", [0.03, R32])
def test_grown_map_with_float32_resolution_has_no_frontier_beyond_its_edge(resolution):
    """The warehouse mission that never ended: the first map (the known part, 15 m above the
    map's bottom) anchors the planning grid of 0.09 m cells; the grown map reaches the bottom
    edge. With the float32 resolution the planning cells drifted from the fine cells by 2e-8
    of a cell per cell, the frame gained a row of unknown slivers below the map, and the free
    cells along the edge stayed frontiers that no scan can clear."""
    full = _hall()
    eng = ExplorationEngine(EngineConfig(planner="nearest"))
    pose = (1.5, 18.0)
    first = OccupancyGrid(full[501:], resolution, (0.0, 501 * 0.03, 0.0))  # origin in float64, as SLAM sends it
    eng.update(first, pose, stamp=0.0)
    plan = eng.update(OccupancyGrid(full, resolution, (0.0, 0.0, 0.0)), pose, stamp=1.0)
    assert plan.status == "done", plan.reason
    assert plan.frontiers == 0
    assert eng.frame.corner[1] == pytest.approx(0.0, abs=1e-6)  # no planning row below the map
    assert eng.frame.shape[0] == 699 // 3


def test_float32_resolution_keeps_walls_one_planning_cell_thin():
    """Far from the anchor the float32 drift made every fine cell overlap its neighbouring
    planning cell by a sliver, and the conservative rule (any occupied share blocks) grew each
    wall by a planning cell: the belief must be the one of the exact resolution."""
    full = _hall()
    full[100:103, :] = OCC  # a wall one planning cell thick, 15 m below the anchor
    full[100:103, 40:60] = FREE  # with a door of 0.6 m
    beliefs = []
    for res in (0.03, R32):
        eng = ExplorationEngine(EngineConfig(planner="nearest"))
        eng.update(OccupancyGrid(full[501:], res, (0.0, 501 * 0.03, 0.0)), (1.5, 18.0), stamp=0.0)
        eng.update(OccupancyGrid(full, res, (0.0, 0.0, 0.0)), (1.5, 18.0), stamp=1.0)
        beliefs.append(eng.state.belief.copy())
    assert beliefs[0].shape == beliefs[1].shape
    assert (beliefs[0] == beliefs[1]).all()


def test_sent_decimal_and_lattice():
    assert _sent_decimal(R32) == 0.03
    assert _sent_decimal(float(np.float32(0.05))) == 0.05
    assert _sent_decimal(float(np.float32(0.04491))) == 0.04491
    for exact in (0.03, 0.05, 0.1, 1.0, 0.125):  # a float64 that is no float32, or one exact in both
        assert _sent_decimal(exact) == exact
    assert _on_lattice(-25.0000003, -9.43, 0.03) == pytest.approx(-25.0, abs=1e-12)
    assert _on_lattice(-9.445, -9.43, 0.03) == -9.445  # half a cell off: a shifted map, kept


def _drive(eng: ExplorationEngine, grid: OccupancyGrid, pose: tuple[float, float], decisions: int):
    """Teleport to each waypoint, one decision a second, on the same (fully known) grid."""
    plan = None
    for k in range(decisions):
        plan = eng.update(grid, pose, stamp=float(k))
        if plan.status != "exploring":
            return plan, k
        pose = plan.waypoint
    return plan, decisions


def test_reached_frontiers_that_stay_are_blacklisted_even_when_left_at_once():
    """A hall whose top row is free up to the grid's edge: the planning frame's top lies on the
    node lattice above it, so the free cells along the edge are frontiers next to unknown cells
    no scan can see. The nearest planner reaches one, moves on to the next along the row, and
    never chooses a reached one again, so the arrival rule (a goal still chosen ARRIVED_S after
    the robot reached it) never fired: each goal the robot reached that is still a frontier
    ARRIVED_S later must end in the blacklist, and the robot done."""
    data = np.full((60, 400), FREE, dtype=np.int8)  # 3 m x 20 m at 0.05 m, ROS row order
    data[:, :2] = data[:, -2:] = OCC
    data[:2, :] = OCC
    grid = OccupancyGrid(data, 0.05, (0.0, 0.0, 0.0))
    eng = ExplorationEngine(EngineConfig(planner="nearest"))
    plan, k = _drive(eng, grid, (1.0, 1.5), 400)
    assert plan.status == "done", plan.reason
    assert k <= 60  # one pass along the row (before: 344 decisions, hopping a cell at a time)
    assert eng.stats["blacklisted"] >= 1
    assert all(y > 2.5 for _, y in eng.blacklist_m)  # only goals along the top edge


def test_reached_frontier_that_a_scan_clears_is_not_blacklisted():
    """The rule blacklists only what stays a frontier: a hall whose right half is unknown until
    the robot comes within 2 m of it (its map then shows free floor and the far wall) ends
    done with nothing blacklisted."""
    truth = np.full((60, 400), FREE, dtype=np.int8)
    truth[:, :2] = truth[:, -2:] = OCC
    truth[:2, :] = truth[-2:, :] = OCC
    seen = truth.copy()
    seen[:, 200:] = -1
    eng = ExplorationEngine(EngineConfig(planner="nearest"))
    pose, plan = (1.0, 1.5), None
    for k in range(300):
        col = int(pose[0] / 0.05) + 40
        seen[:, :col] = truth[:, :col]
        plan = eng.update(OccupancyGrid(seen, 0.05, (0.0, 0.0, 0.0)), pose, stamp=float(k))
        if plan.status != "exploring":
            break
        pose = plan.waypoint
    assert plan.status == "done", plan.reason
    assert eng.stats["blacklisted"] == 0
