"""The belief-only planning engine (deepexplore.online): the robot's grid in, a waypoint out.

The closed loops use a test-side fake robot: a 0.05 m ground truth made from a generated
0.4 m office (offset by a few fine cells, so that walls straddle the planning cells), a lidar
on it, and the OccupancyGrid its SLAM would publish (optionally cropped to what is known, so
the grid grows, and with cells flipped at random, as SLAM does).
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from deepexplore.cli import main
from deepexplore.graph.informative import InformativeGraph
from deepexplore.maps import load_map
from deepexplore.maps.loaders import load_ros_map
from deepexplore.online import (
    EngineConfig,
    ExplorationEngine,
    GridError,
    OccupancyGrid,
    frame_covering,
    inflate,
    inflation_kernel,
    load_occupancy_grid,
    parse_pose,
    resample,
    ros_to_belief,
)
from deepexplore.online.simrobot import SimRobot
from deepexplore.planners.oracle import OraclePlanner
from deepexplore.sensing.belief import FREE, OCCUPIED, UNKNOWN

SANDBOX = Path(__file__).resolve().parents[2] / "shared" / "maps" / "ros" / "tb3_sandbox.yaml"
OFFICE = "office:1:width_m=30,height_m=20,corridors_x=2,corridors_y=1"
SMALL_OFFICE = "office:2:width_m=24,height_m=16,corridors_x=2,corridors_y=1"


def FakeRobot(spec: str = OFFICE, pad: tuple[int, int] = (5, 3), origin: tuple[float, float] = (-1.0, 2.0),
              seed: int = 0) -> SimRobot:
    """The test-side robot: ``spec`` at 0.05 m, offset by ``pad`` fine cells, a 10 m lidar."""
    return SimRobot(load_map(spec), upsample=8, pad=pad, origin=origin, sensor_range_m=10.0, seed=seed)


def explore(engine: ExplorationEngine, robot: FakeRobot, slam: bool = False, max_steps: int = 400):
    """Closed loop until the engine stops exploring; (last plan, every plan)."""
    plans = []
    for step in range(max_steps):
        robot.scan()
        plan = engine.update(robot.grid(slam), robot.pose, stamp=float(step))
        plans.append(plan)
        if plan.status != "exploring":
            return plan, plans
        robot.move_to(plan.waypoint)
    raise AssertionError(f"not done after {max_steps} steps: {plans[-1]}")


def room(width_m: float = 8.0, height_m: float = 6.0, res: float = 0.05, known: bool = True) -> np.ndarray:
    """A walled rectangle as a belief (image row order): free inside, 1-cell walls around."""
    h, w = round(height_m / res), round(width_m / res)
    b = np.full((h, w), FREE if known else UNKNOWN, dtype=np.uint8)
    b[0, :] = b[-1, :] = b[:, 0] = b[:, -1] = OCCUPIED
    return b


# ---------------------------------------------------------------------------- the grid


@pytest.mark.parametrize("fine, coarse", [(0.05, 0.4), (0.03, 0.4), (0.1, 0.4), (0.07, 0.2), (0.5, 0.4)])
def test_resampling_never_opens_a_wall(fine, coarse):
    """Every planning cell that any occupied fine cell overlaps is occupied; a free planning
    cell holds no occupied fine cell and enough known free area; random grids and offsets."""
    rng = np.random.default_rng(int(fine * 1000))
    for _ in range(5):
        h, w = rng.integers(20, 60, size=2)
        data = rng.choice(np.array([-1, 0, 100, 30], dtype=np.int8), size=(h, w), p=[0.3, 0.55, 0.1, 0.05])
        origin = tuple(rng.uniform(-3, 3, size=2))
        grid = OccupancyGrid(data, fine, origin)
        anchor = tuple(rng.uniform(-1, 1, size=2))
        frame = frame_covering(grid, coarse, anchor, align=int(rng.integers(1, 6)))
        b = resample(grid, frame, free_fraction=0.5)
        hc = frame.shape[0]
        eps = 1e-6
        for i, j in zip(*np.nonzero(data >= 65), strict=True):  # ROS row i (bottom-up), column j
            x0, y0 = origin[0] + j * fine, origin[1] + i * fine
            c_lo = math.floor((x0 + eps - frame.corner[0]) / coarse)
            c_hi = math.floor((x0 + fine - eps - frame.corner[0]) / coarse)
            u_lo = math.floor((y0 + eps - frame.corner[1]) / coarse)
            u_hi = math.floor((y0 + fine - eps - frame.corner[1]) / coarse)
            for c in range(c_lo, c_hi + 1):
                for u in range(u_lo, u_hi + 1):
                    assert b[hc - 1 - u, c] == OCCUPIED
        # Free cells: by brute force over the fine cells' areas.
        for row, col in zip(*np.nonzero(b == FREE), strict=True):
            cx0, cy0 = frame.corner[0] + col * coarse, frame.corner[1] + (hc - 1 - row) * coarse
            ox = np.clip(np.minimum(origin[0] + (np.arange(w) + 1) * fine, cx0 + coarse)
                         - np.maximum(origin[0] + np.arange(w) * fine, cx0), 0, None)
            oy = np.clip(np.minimum(origin[1] + (np.arange(h) + 1) * fine, cy0 + coarse)
                         - np.maximum(origin[1] + np.arange(h) * fine, cy0), 0, None)
            area = oy[:, None] * ox[None, :]
            assert not ((area > 1e-9) & (data >= 65)).any()
            assert (area * ((data >= 0) & (data <= 19))).sum() >= 0.5 * coarse * coarse - 1e-9


def test_a_thin_wall_stays_closed_whatever_the_offset():
    """A 1-cell wall between two known free halves separates them on the planning grid."""
    for shift in range(8):
        b = np.full((80, 96), FREE, dtype=np.uint8)
        b[:, 40 + shift] = OCCUPIED
        frame_grid = OccupancyGrid.from_belief(b, 0.05, (0.0, 0.0))
        frame = frame_covering(frame_grid, 0.4, (0.0, 0.0))
        coarse = resample(frame_grid, frame)
        labels, n = ndimage.label(coarse == FREE)
        assert n == 2


def test_ros_row_order_origin_and_metres_round_trip():
    """ROS row 0 is at the origin's y (bottom): a cell there lands in the planning grid's
    bottom row, at its metric position, and metres -> cell -> metres stays within a cell."""
    data = np.zeros((40, 56), dtype=np.int8)  # 2.0 m high, 2.8 m wide at 0.05 m
    data[3, 50] = 100  # ROS row 3 -> y = origin_y + 0.175; column 50 -> x = origin_x + 2.525
    origin = (-1.2, 3.6, 0.0)
    grid = OccupancyGrid(data, 0.05, origin)
    engine = ExplorationEngine(EngineConfig(planner="nearest", planning_cell=0.4))
    engine.update(grid, (-0.5, 4.5))
    frame = engine.frame
    x, y = origin[0] + 50.5 * 0.05, origin[1] + 3.5 * 0.05
    col, row = frame.cell_of(x, y)
    assert row == frame.shape[0] - 1  # the bottom row of the image-order belief
    assert engine.state.belief[row, col] == OCCUPIED
    assert (engine.state.belief == OCCUPIED).sum() == 1
    cx, cy = frame.world_of(col, row)
    assert abs(cx - x) <= 0.2 + 1e-9 and abs(cy - y) <= 0.2 + 1e-9
    # full-resolution conversions both ways
    belief = ros_to_belief(grid)
    assert belief[-1 - 3, 50] == OCCUPIED and belief[0, 0] == FREE
    assert np.array_equal(OccupancyGrid.from_belief(belief, 0.05, origin).data, data)
    flat = OccupancyGrid.from_flat(data.ravel().tolist(), 56, 40, 0.05, origin)
    assert np.array_equal(flat.data, data)


def test_grid_input_is_checked():
    with pytest.raises(GridError, match="yaw"):
        OccupancyGrid(np.zeros((4, 4), np.int8), 0.05, (0.0, 0.0, 0.5))
    with pytest.raises(GridError, match="resolution"):
        OccupancyGrid(np.zeros((4, 4), np.int8), 0.0)
    with pytest.raises(GridError, match="width x height"):
        OccupancyGrid.from_flat([0] * 10, 4, 4, 0.05)
    with pytest.raises(GridError, match="free_thresh"):
        OccupancyGrid(np.zeros((4, 4), np.int8), 0.05, free_thresh=0.7, occupied_thresh=0.6)
    assert OccupancyGrid(np.zeros((4, 4), np.int8), 0.05, (0.0, 0.0, 2 * math.pi)).origin == (0.0, 0.0, 0.0)


def test_inflation_by_the_robot_radius():
    assert inflation_kernel(0.2, 0.4) is None  # half a cell: a free cell's centre is that far from any wall
    k = inflation_kernel(0.3, 0.4)
    assert k.shape == (3, 3) and k.all()
    b = np.full((9, 9), FREE, dtype=np.uint8)
    b[4, 0:3] = OCCUPIED
    b[4, 5:] = OCCUPIED  # a 2-cell gap at columns 3-4
    assert (inflate(b, inflation_kernel(0.2, 0.4))[4, 3:5] == FREE).all()
    wide = inflate(b, inflation_kernel(0.3, 0.4))
    assert (wide[4, 3:5] == OCCUPIED).all() and (wide[3, 3:5] == OCCUPIED).all()
    u = b.copy()
    u[0, :] = UNKNOWN
    assert (inflate(u, k)[0] == UNKNOWN).all()  # unknown stays unknown


def test_speckle_is_not_inflated_but_walls_are():
    """One occupied cell alone (SLAM speckle, a chair leg) blocks itself only; a wall, a
    connected run of occupied cells, is inflated by the robot's disc."""
    b = np.full((21, 21), FREE, dtype=np.uint8)
    b[10, 10] = OCCUPIED
    b[3, 2:8] = OCCUPIED
    out = inflate(b, inflation_kernel(0.2, 0.1))
    assert (out == OCCUPIED).sum() - (b == OCCUPIED).sum() > 0
    assert out[10, 10] == OCCUPIED and out[10, 9] == FREE and out[9, 10] == FREE
    assert out[5, 4] == OCCUPIED and out[6, 4] == FREE  # two cells under the wall: within 0.2 m


@pytest.mark.parametrize("gap_m, fits", [(0.45, True), (0.5, True), (0.35, False)])
def test_the_planning_grid_keeps_every_gap_the_robot_fits_through(gap_m, fits):
    """On 0.1 m planning cells over a 0.05 m grid, a 0.4 m wide robot passes a wall gap as soon
    as it fits at the grid's resolution (2 r + one grid cell), wherever the gap lies against
    the planning cells; inflating on the planning cells themselves would need 0.6 m."""
    for offset in range(2):
        b = room(8.0, 6.0, 0.05)
        n = round(gap_m / 0.05)
        b[:, 80] = OCCUPIED
        b[50 + offset:50 + offset + n, 80] = FREE
        b[:, 100:-1] = UNKNOWN
        grid = OccupancyGrid.from_belief(b, 0.05, (0.0, 0.0))
        plan = ExplorationEngine(EngineConfig(robot_radius=0.2)).update(grid, (2.0, 3.0))
        assert plan.status == ("exploring" if fits else "done"), (offset, plan.reason)
    engine = ExplorationEngine(EngineConfig(robot_radius=0.2))
    engine.update(grid, (2.0, 3.0))
    assert engine.frame.resolution == pytest.approx(0.1)


# ---------------------------------------------------------------------------- closed loops


@pytest.mark.parametrize("planner, slam", [("nearest", False), ("nearest", True), ("utility", False),
                                           ("hierarchical", False)])
def test_closed_loop_explores_an_office_to_completion(planner, slam):
    robot = FakeRobot()
    engine = ExplorationEngine(EngineConfig(planner=planner, robot_radius=0.2))
    plan, plans = explore(engine, robot, slam=slam)
    assert plan.status == "done", plan
    assert robot.explored >= 0.98
    assert all(p.waypoint is not None for p in plans[:-1])
    if slam:  # the grid grew and cells flipped: both took the rebuild path, and the loop went on
        kinds = {p.graph_update for p in plans}
        assert {"rebuild: growth", "rebuild: flip"} <= kinds
        assert engine.stats["rebuild: growth"] >= 2


def test_closed_loop_drl_with_a_growing_noisy_grid():
    robot = FakeRobot(SMALL_OFFICE, pad=(2, 6))
    engine = ExplorationEngine(EngineConfig(planner="drl", robot_radius=0.2))
    plan, plans = explore(engine, robot, slam=True)
    assert plan.status == "done" and robot.explored >= 0.98
    assert any(p.source == "planner" for p in plans)


def test_small_profile_plans_on_the_grids_own_cells():
    """The small profile counts in cells: it plans at the grid's resolution (here 0.2 m), its
    planners read 4-cell frontier blocks, and done still waits for every frontier cell."""
    robot = SimRobot(load_map(SMALL_OFFICE), upsample=2, sensor_range_m=10.0)
    engine = ExplorationEngine(EngineConfig(planner="nearest", profile="small"))
    plan, _ = explore(engine, robot)
    assert engine.frame.resolution == pytest.approx(0.2)
    assert plan.status == "done" and robot.explored >= 0.98


def test_the_docs_example_runs(capsys):
    text = (Path(__file__).resolve().parents[1] / "docs" / "robot.md").read_text(encoding="utf-8")
    code = text.split("## A runnable example", 1)[1].split("```python", 1)[1].split("```", 1)[0]
    exec(compile(code, "docs/robot.md", "exec"), {})
    assert capsys.readouterr().out.startswith("exploring (")


def test_incremental_update_equals_a_rebuild():
    """Where only unknown or occupied cells change (here: scans, then a wall removed), the
    graph is updated in the changed box and equals one built from scratch."""
    robot = FakeRobot()
    engine = ExplorationEngine(EngineConfig(planner="nearest"))
    kinds = []
    for step in range(6):
        robot.scan()
        plan = engine.update(robot.grid(), robot.pose, stamp=float(step))
        kinds.append(plan.graph_update)
        robot.move_to(plan.waypoint)
    grid = robot.grid()
    opened = grid.data.copy()
    walls = np.argwhere(opened == 100)
    opened[tuple(walls[len(walls) // 2])] = 0  # one wall cell becomes free: occupied -> free only
    for g in (grid, OccupancyGrid(opened, grid.resolution, grid.origin)):
        plan = engine.update(g, robot.pose, stamp=10.0)
        kinds.append(plan.graph_update)
    assert "incremental" in kinds
    st = engine.state
    g = st.graph
    ref = InformativeGraph(st.belief.shape, tuple(g.coords[g.index_of_key[g.extra_key]]), engine.sim_config)
    ref.add_anchors(st.belief, g.coords[: g.n][g.keys[: g.n] > g.num_lattice])  # the gaps it joined
    ref.visited_keys[:] = g.visited_keys
    h, w = st.belief.shape
    ref.update_all(st.belief, st.frontiers, (0, w - 1, 0, h - 1))
    assert ref.state_by_key() == g.state_by_key()


def test_a_free_cell_turning_occupied_rebuilds_and_growth_keeps_the_guidepost():
    robot = FakeRobot()
    # 0.4 m cells: every visited node is a lattice node here (at finer cells the robot's own cell,
    # a rebuilt graph's extra node, can be visited too, and does not outlive the next rebuild)
    engine = ExplorationEngine(EngineConfig(planner="nearest", planning_cell=0.4))
    for step in range(8):
        robot.scan()
        plan = engine.update(robot.grid(), robot.pose, stamp=float(step))
        robot.move_to(plan.waypoint)
    robot.scan()
    plan = engine.update(robot.grid(), robot.pose, stamp=8.0)
    nodes, _ = engine.graph_m()
    visited = {tuple(np.round(p, 3)) for p in nodes[engine.state.graph.visited]}
    # SLAM grows the map by 2.4 m to the left and 1.2 m down (unknown there): the rebuilt graph
    # has its nodes at the same places (the lattice is anchored in metres) and the same visited set.
    grid = robot.grid()
    grown = np.full((grid.height + 24, grid.width + 48), -1, dtype=np.int8)
    grown[24:, 48:] = grid.data
    big = OccupancyGrid(grown, grid.resolution, (grid.origin[0] - 2.4, grid.origin[1] - 1.2))
    again = engine.update(big, robot.pose, stamp=9.0)
    assert again.graph_update == "rebuild: growth" and again.status == "exploring"
    nodes2, _ = engine.graph_m()
    assert {tuple(np.round(p, 3)) for p in nodes2[engine.state.graph.visited]} >= visited
    assert again.goal == pytest.approx(plan.goal)
    # SLAM flips a free area next to the robot to occupied: rebuild, no node left in it
    data = big.data.copy()
    i = round((robot.pose[1] - big.origin[1]) / big.resolution)
    j = round((robot.pose[0] - big.origin[0]) / big.resolution)
    data[i - 30:i + 30, j + 10:j + 60] = 100
    flipped = engine.update(OccupancyGrid(data, big.resolution, big.origin), robot.pose, stamp=10.0)
    assert flipped.graph_update == "rebuild: flip" and flipped.status == "exploring"
    g = engine.state.graph
    assert (engine.state.belief[g.coords[: g.n, 1], g.coords[: g.n, 0]] == FREE).all()


# ---------------------------------------------------------------------------- awkward starts, refusals


def test_start_inside_an_inflated_obstacle_is_snapped():
    b = room(known=True)
    b[:, 60:] = UNKNOWN  # something left to explore
    grid = OccupancyGrid.from_belief(b, 0.05, (0.0, 0.0))
    engine = ExplorationEngine(EngineConfig(planner="nearest", robot_radius=0.35))
    plan = engine.update(grid, (0.1, 3.0))  # 5 cm from the left wall
    assert plan.status == "exploring" and "obstacle" in plan.reason and "planning from the free cell" in plan.reason
    assert plan.waypoint is not None


def test_start_on_unknown_snaps_or_reports_stuck():
    b = room(known=True)
    b[:, 60:] = UNKNOWN
    grid = OccupancyGrid.from_belief(b, 0.05, (0.0, 0.0))
    engine = ExplorationEngine(EngineConfig(planner="nearest", snap_radius=1.0))
    near = engine.update(grid, (3.4, 3.0))  # just inside the unknown part
    assert near.status == "exploring" and "unknown" in near.reason
    far = ExplorationEngine(EngineConfig(planner="nearest")).update(grid, (7.0, 3.0))
    assert far.status == "stuck" and "no free cell lies within snap_radius" in far.reason and far.waypoint is None
    outside = ExplorationEngine(EngineConfig(planner="nearest")).update(grid, (50.0, -20.0))
    assert outside.status == "stuck" and "outside the map" in outside.reason
    nan = ExplorationEngine(EngineConfig(planner="nearest")).update(grid, (float("nan"), 1.0))
    assert nan.status == "stuck" and "not finite" in nan.reason
    nothing = OccupancyGrid(np.full((40, 40), -1, np.int8), 0.05)
    assert ExplorationEngine(EngineConfig()).update(nothing, (1.0, 1.0)).status == "stuck"


@pytest.mark.parametrize("name", ["oracle", "rollout", "oracle:budget=5"])
def test_privileged_planners_are_refused(name):
    with pytest.raises(ValueError, match="ground-truth"):
        EngineConfig(planner=name)


def test_privileged_planner_objects_are_refused_and_the_state_has_no_ground_truth():
    with pytest.raises(ValueError, match="ground-truth"):
        ExplorationEngine(planner=OraclePlanner())
    robot = FakeRobot()
    robot.scan()
    engine = ExplorationEngine(EngineConfig(planner="nearest"))
    engine.update(robot.grid(), robot.pose)
    for name in ("map", "reachable", "ground_truth", "num_reachable", "done"):
        assert not hasattr(engine.state, name)


def test_engine_config_is_checked():
    with pytest.raises(ValueError, match="profile"):
        EngineConfig(profile="huge")
    with pytest.raises(ValueError, match="robot_radius"):
        EngineConfig(robot_radius=-1.0)
    with pytest.raises(ValueError, match="progress_timeout"):
        EngineConfig(progress_timeout=0)
    for bad in (0.0, -0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=r"planning_cell must be a finite length > 0 metres"):
            EngineConfig(planning_cell=bad)
    with pytest.raises(ValueError, match="unknown planner"):
        ExplorationEngine(EngineConfig(planner="nosuch"))


# ---------------------------------------------------------------------------- blacklist, done, return


def test_a_goal_without_progress_is_blacklisted():
    robot = FakeRobot()
    robot.scan()
    engine = ExplorationEngine(EngineConfig(planner="nearest", progress_timeout=30.0))
    goals = [engine.update(robot.grid(), robot.pose, stamp=t).goal for t in (0.0, 10.0, 20.0, 29.0)]
    assert len({tuple(np.round(g, 3)) for g in goals}) == 1 and engine.stats["blacklisted"] == 0
    later = engine.update(robot.grid(), robot.pose, stamp=31.0)  # the robot never moved: 31 s without progress
    assert engine.stats["blacklisted"] == 1 and later.status == "exploring"
    assert later.goal != pytest.approx(goals[0])
    assert engine.blacklist_m == [pytest.approx(goals[0])]


class AlternatingPlanner:
    """Chooses two frontier nodes in turn, one per decision: the flip of a nearest-frontier
    choice as a robot passes the midpoint between two nodes, with no progress towards either."""

    name = "alternating"

    def reset(self, sim) -> None:
        self.calls = 0

    def plan(self, sim) -> int:
        dist, _ = sim.graph.shortest_paths(sim.current)
        cand = sim.frontier_candidates(np.isfinite(dist))
        self.calls += 1
        return int(cand[0] if self.calls % 2 else cand[-1])


def test_goals_chosen_in_turn_without_progress_are_blacklisted():
    """Two goals chosen in turn each keep their own progress record: the flip does not restart
    the timeout, so one of them is blacklisted once progress_timeout has passed."""
    robot = FakeRobot()
    robot.scan()
    engine = ExplorationEngine(EngineConfig(progress_timeout=30.0), planner=AlternatingPlanner())
    plans = [engine.update(robot.grid(), robot.pose, stamp=t) for t in np.arange(0.0, 29.5, 0.5)]
    assert len({tuple(np.round(p.goal, 3)) for p in plans}) == 2 and engine.stats["blacklisted"] == 0
    for t in np.arange(29.5, 32.0, 0.5):  # the robot stands still: no progress towards either
        plan = engine.update(robot.grid(), robot.pose, stamp=t)
    assert engine.stats["blacklisted"] >= 1 and plan.status == "exploring"
    assert engine.blacklist_m[0] in [pytest.approx(p.goal) for p in plans[:2]]


def test_a_frontier_the_robot_cannot_clear_is_given_up_and_exploration_ends():
    """An unknown hole the robot's scans never resolve (the grid never changes): the robot
    goes there, stands at the goal, which is blacklisted after ARRIVED_S, and the engine
    ends done, long before a progress timeout per goal would."""
    b = room()
    b[50:62, 70:82] = UNKNOWN  # 0.6 m x 0.6 m never seen
    grid = OccupancyGrid.from_belief(b, 0.05, (0.0, 0.0))
    engine = ExplorationEngine(EngineConfig(planner="nearest", progress_timeout=30.0))
    pose = (1.0, 1.0)
    for t in range(120):
        plan = engine.update(grid, pose, stamp=float(t))
        if plan.status != "exploring":
            break
        pose = plan.waypoint
    assert plan.status == "done" and "blacklisted" in plan.reason
    assert t < 60 and engine.stats["blacklisted"] >= 1


def test_done_in_a_known_room_and_return_to_start():
    grid = OccupancyGrid.from_belief(room(), 0.05, (0.0, 0.0))
    engine = ExplorationEngine(EngineConfig(planner="nearest", return_to_start=True))
    first = engine.update(grid, (2.0, 2.0))
    assert first.status == "done" and first.waypoint is None  # already at the start
    away = engine.update(grid, (6.0, 4.0))
    assert away.status == "done" and away.source == "return" and away.waypoint == pytest.approx((2.0, 2.0))
    plain = ExplorationEngine(EngineConfig(planner="nearest")).update(grid, (6.0, 4.0))
    assert plain.status == "done" and plain.waypoint is None and "no reachable frontier" in plain.reason


def test_frontier_behind_a_narrow_gap_is_not_reachable_for_a_wide_robot():
    b = room(known=True)
    b[:, 80] = OCCUPIED
    b[53:67, 80] = FREE  # a 0.7 m gap in the wall at x = 4 m
    b[:, 100:-1] = UNKNOWN  # unknown beyond it
    grid = OccupancyGrid.from_belief(b, 0.05, (0.0, 0.0))
    # 0.1 m planning cells (from the 0.05 m grid): a 0.4 m wide robot fits, a 0.9 m one does not
    narrow = ExplorationEngine(EngineConfig(robot_radius=0.2)).update(grid, (2.0, 3.0))
    wide = ExplorationEngine(EngineConfig(robot_radius=0.45)).update(grid, (2.0, 3.0))
    assert narrow.status == "exploring"
    assert wide.status == "done" and "unreachable" in wide.reason


def test_visualisation_helpers_are_in_metres():
    robot = FakeRobot()
    robot.scan()
    engine = ExplorationEngine(EngineConfig())
    assert engine.frontiers_m().shape == (0, 2)
    engine.update(robot.grid(), robot.pose)
    pts = engine.frontiers_m()
    nodes, edges = engine.graph_m()
    assert len(pts) > 0 and pts.shape[1] == 2 and nodes.shape[1] == 2 and edges.shape[1] == 2
    h, w = robot.free.shape
    x0, y0 = robot.origin
    r = robot.resolution
    for p in (pts, nodes):
        assert (p[:, 0] >= x0).all() and (p[:, 0] <= x0 + w * r).all()
        assert (p[:, 1] >= y0).all() and (p[:, 1] <= y0 + h * r).all()


# ---------------------------------------------------------------------------- saved maps, CLI


def test_parse_pose():
    assert parse_pose("1.5,-2") == (1.5, -2.0)
    assert parse_pose("1,2,0.5") == (1.0, 2.0, 0.5)
    for bad in ("1", "a,b", "1,2,3,4", "nan,1"):
        with pytest.raises(ValueError, match="X,Y"):
            parse_pose(bad)


@pytest.mark.skipif(not SANDBOX.exists(), reason="../shared/maps/ros is absent")
def test_saved_map_reads_as_map_server_publishes_it():
    grid = load_occupancy_grid(SANDBOX)
    gm = load_ros_map(SANDBOX)
    assert grid.resolution == gm.resolution and grid.origin[:2] == gm.origin
    assert set(np.unique(grid.data)) <= {-1, 0, 100}
    assert np.array_equal(grid.data[::-1] == 0, gm.free)  # ROS rows are the image's, bottom up


@pytest.mark.skipif(not SANDBOX.exists(), reason="../shared/maps/ros is absent")
def test_cli_plan_on_a_saved_map(tmp_path, capsys):
    # The sandbox is fully mapped: done. Hide its right half (205 = unknown in the PGM) and it
    # has frontiers: a waypoint.
    assert main(["plan", "--map", str(SANDBOX), "--pose=-1.0,0.0"]) == 0
    assert "status        done" in capsys.readouterr().out
    shutil.copy(SANDBOX, tmp_path / SANDBOX.name)
    from PIL import Image

    with Image.open(SANDBOX.with_name("tb3_sandbox.pgm")) as im:
        pix = np.asarray(im).copy()
    pix[:, pix.shape[1] // 2:] = 205
    Image.fromarray(pix).save(tmp_path / "tb3_sandbox.pgm")
    rc = main(["plan", "--map", str(tmp_path / SANDBOX.name), "--pose=-1.0,0.0", "--planner", "nearest"])
    out = capsys.readouterr().out
    assert rc == 0 and "status        exploring" in out
    line = next(s for s in out.splitlines() if s.startswith("waypoint"))
    x, y = (float(v) for v in line.split(None, 1)[1].split(","))
    assert -3.0 < x < 1.0 and -3.0 < y < 3.0
    rc = main(["plan", "--map", str(tmp_path / SANDBOX.name), "--pose=-1.0,0.0", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 0 and doc["status"] == "exploring" and len(doc["waypoint"]) == 2 and doc["total_s"] > 0


def test_cli_plan_reports_bad_input(tmp_path, capsys):
    assert main(["plan", "--map", str(tmp_path / "none.yaml"), "--pose", "1,2"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["plan", "--map", str(tmp_path / "none.yaml"), "--pose", "1"]) == 2
    assert "X,Y" in capsys.readouterr().err
    assert main(["plan", "--map", str(tmp_path / "none.yaml"), "--pose", "1,2", "--planner", "oracle"]) == 2
    assert "ground-truth" in capsys.readouterr().err
    assert main(["plan", "--map", str(tmp_path / "none.yaml"), "--pose", "1,2", "--planning-cell", "0"]) == 2
    assert "planning_cell must be a finite length > 0" in capsys.readouterr().err
    # A ground-truth planner through the engine, asked for by name: refused, with the motion to use.
    office = "office:1:width_m=40,height_m=30,corridors_x=1,corridors_y=1"
    assert main(["explore", "--map", office, "--planner", "oracle", "--motion", "engine"]) == 2
    assert "--motion continuous" in capsys.readouterr().err


# ---------------------------------------------------------------------------- benchmark through the engine


def test_engine_episode_explores_to_done_from_the_grid_alone():
    from deepexplore.config import PROFILES
    from deepexplore.online.closedloop import run_engine_episode

    result = run_engine_episode(load_map(SMALL_OFFICE), "nearest", PROFILES["large"])
    assert result.end_reason == "done" and result.success and result.explored >= 0.99
    assert result.distance_m > 0 and result.makespan_s > result.distance_m / PROFILES["large"].robot_speed
    assert len(result.planning_s) == result.decisions > 1
    rec = result.record()
    assert rec["distance_m"] == pytest.approx(result.distance_m, abs=0.01) and "makespan_s" in rec


def test_benchmark_through_the_engine(capsys, tmp_path):
    out = tmp_path / "engine.json"
    assert main(["benchmark", "--profile", "large", "--motion", "engine", "--planners", "nearest,utility",
                 "--maps", SMALL_OFFICE, "--n", "1", "--json", str(out)]) == 0
    records = json.loads(out.read_text())["episodes"]
    assert {r["planner"] for r in records} == {"nearest", "utility"}
    assert all(r["end_reason"] == "done" and r["explored"] >= 0.99 for r in records)
    assert "engine motion" in capsys.readouterr().out
    assert main(["benchmark", "--profile", "large", "--motion", "engine", "--planners", "oracle",
                 "--maps", SMALL_OFFICE, "--n", "1"]) == 2
    assert "ground truth" in capsys.readouterr().err
