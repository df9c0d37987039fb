"""The ROS nodes' pure parts, without ROS (the normal suite): message conversion, map updates,
parameters, the driving robot of the simulator bridge and the planner node's core.
The nodes themselves run in tests/test_ros.py (``-m ros``)."""

from __future__ import annotations

import json
import math
import sys
from types import SimpleNamespace as NS

import numpy as np
import pytest

from deepexplore.maps import load_map
from deepexplore.online import EngineConfig, GridError, OccupancyGrid
from deepexplore.ros.convert import (
    MapState,
    apply_patch,
    changed_box,
    grid_fields,
    grid_from_msg,
    plan_status,
    pose2d,
    quaternion_of_yaw,
    yaw_of_quaternion,
)
from deepexplore.ros.params import BridgeParams, ParamError, PlannerParams
from deepexplore.ros.planner_node import PlannerCore, main, marker_geometry
from deepexplore.ros.simdrive import DrivingRobot, bridge_robot
from deepexplore.sensing.belief import FREE, UNKNOWN

SMALL_OFFICE = "office:2:width_m=24,height_m=16,corridors_x=2,corridors_y=1"


def grid_msg(grid: OccupancyGrid, frame: str = "map", stamp: float = 0.0, as_bytes: bool = False) -> NS:
    """A nav_msgs/OccupancyGrid look-alike of ``grid`` (the attributes the nodes read)."""
    f = grid_fields(grid)
    x, y, z, w = quaternion_of_yaw(f["origin"][2])
    origin = NS(position=NS(x=f["origin"][0], y=f["origin"][1], z=0.0), orientation=NS(x=x, y=y, z=z, w=w))
    data = np.asarray(f["data"], dtype=np.int8).tobytes() if as_bytes else f["data"]
    return NS(header=NS(frame_id=frame, stamp=stamp),
              info=NS(width=f["width"], height=f["height"], resolution=f["resolution"], origin=origin), data=data)


def update_msg(x: int, y: int, patch: np.ndarray, stamp: float = 0.0) -> NS:
    h, w = patch.shape
    return NS(header=NS(frame_id="map", stamp=stamp), x=x, y=y, width=w, height=h, data=patch.ravel().tolist())


def test_quaternion_and_pose_round_trip():
    for yaw in (0.0, 0.3, -2.0, math.pi - 1e-3):
        assert yaw_of_quaternion(*quaternion_of_yaw(yaw)) == pytest.approx(yaw)
    q = quaternion_of_yaw(1.25)
    pose = NS(position=NS(x=1.5, y=-2.0, z=0.0), orientation=NS(x=q[0], y=q[1], z=q[2], w=q[3]))
    assert pose2d(pose) == pytest.approx((1.5, -2.0, 1.25))


def test_grid_message_round_trip_in_ros_row_order():
    data = np.full((4, 6), -1, dtype=np.int8)
    data[0, :] = 100          # row 0: the bottom row, at the origin's y
    data[1:3, 1:5] = 0
    data[2, 3] = 50           # between the thresholds: unknown to the engine
    grid = OccupancyGrid(data, 0.05, (-1.0, 2.0, 0.0))
    for as_bytes in (False, True):
        back = grid_from_msg(grid_msg(grid, as_bytes=as_bytes))
        assert np.array_equal(back.data, data) and back.resolution == pytest.approx(0.05)
        assert back.origin == pytest.approx((-1.0, 2.0, 0.0))
    f = grid_fields(grid)
    assert f["data"][:6] == [100] * 6 and (f["width"], f["height"]) == (6, 4)
    # thresholds are the node's (map_server's defaults unless set): 50 reads occupied at 0.4
    assert grid_from_msg(grid_msg(grid), occupied_thresh=0.4).thresholds == (19, 40)


def test_bad_grid_messages_are_refused_with_the_reason():
    grid = OccupancyGrid(np.zeros((3, 3), dtype=np.int8), 0.1)
    msg = grid_msg(grid)
    msg.data = msg.data[:-1]
    with pytest.raises(GridError, match="9 values|8 values"):
        grid_from_msg(msg)
    rotated = grid_msg(grid)
    x, y, z, w = quaternion_of_yaw(0.5)
    rotated.info.origin.orientation = NS(x=x, y=y, z=z, w=w)
    with pytest.raises(GridError, match="axis-aligned"):
        grid_from_msg(rotated)


def test_patches_are_applied_clipped_and_never_in_place():
    base = np.zeros((5, 6), dtype=np.int8)
    patch = np.arange(6, dtype=np.int8).reshape(2, 3) + 1
    out, dropped = apply_patch(base, 2, 1, 3, 2, patch.ravel())
    assert dropped == 0 and np.array_equal(out[1:3, 2:5], patch) and out.sum() == patch.sum()
    assert base.sum() == 0  # a copy: a grid handed out never changes
    out, dropped = apply_patch(base, 4, 4, 3, 2, patch.ravel())     # hangs over the top right corner
    assert dropped == 4 and np.array_equal(out[4, 4:6], patch[0, :2])
    out, dropped = apply_patch(base, -1, 0, 3, 2, patch.ravel())    # over the left edge
    assert dropped == 2 and np.array_equal(out[0:2, 0:2], patch[:, 1:])
    out, dropped = apply_patch(base, 10, 10, 3, 2, patch.ravel())   # wholly outside
    assert dropped == 6 and not out.any()
    with pytest.raises(GridError, match="width x height"):
        apply_patch(base, 0, 0, 3, 3, patch.ravel())


def test_map_state_applies_updates_after_a_full_map():
    state = MapState()
    assert state.grid() is None and not state.apply_update(update_msg(0, 0, np.zeros((1, 1), np.int8)))
    assert state.info.updates_dropped == 1
    old = np.full((4, 5), -1, dtype=np.int8)
    new = old.copy()
    new[1:3, 2:4] = [[0, 0], [100, 0]]
    first = state.set_map(grid_msg(OccupancyGrid(old, 0.05, (1.0, 1.0)), stamp=3.0))
    x, y, w, h = changed_box(old, new)
    assert (x, y, w, h) == (2, 1, 2, 2)
    assert state.apply_update(update_msg(x, y, new[y:y + h, x:x + w], stamp=4.0))
    now = state.grid()
    assert np.array_equal(now.data, new) and now.origin[:2] == (1.0, 1.0) and now.resolution == 0.05
    assert np.array_equal(first.data, old)  # the grid handed out before is untouched
    assert (state.info.maps, state.info.updates, state.info.stamp, state.info.frame_id) == (1, 1, 4.0, "map")
    assert changed_box(new, new) is None
    with pytest.raises(ValueError, match="shapes"):
        changed_box(old, new[:2])


def test_plan_status_is_json_without_the_path():
    core = PlannerCore(PlannerParams())
    grid = OccupancyGrid.from_belief(np.where(np.pad(np.ones((60, 80), bool), 1), FREE, 1).astype(np.uint8), 0.05)
    plan = core.engine.update(grid, (1.0, 1.0), 0.0)
    doc = json.loads(plan_status(plan, state="done", paused=False))
    assert "path" not in doc and doc["path_points"] == len(plan.path) and doc["status"] == plan.status == "done"
    assert doc["state"] == "done" and doc["total_s"] > 0


# ---------------------------------------------------------------------------- parameters


def test_planner_params_mirror_explore_lite_and_build_the_engine_config():
    values = {"planner_frequency": 2, "progress_timeout": 0, "return_to_init": "true", "min_frontier_size": 0.5,
              "robot_radius": 0.3, "visualize": "false"}
    p = PlannerParams.read(lambda name, default: values.get(name, default))
    assert p.planner_frequency == 2.0 and isinstance(p.planner_frequency, float)
    assert p.return_to_init is True and p.visualize is False and p.updates_topic == "/map_updates"
    cfg = p.engine_config()
    assert cfg == EngineConfig(planner="nearest", robot_radius=0.3, min_frontier_size=0.5, progress_timeout=None,
                               return_to_start=True)
    assert PlannerParams.unknown(["planner_frequency", "planer_frequency"]) == ["planer_frequency"]


@pytest.mark.parametrize("name, value, match", [
    ("planner", "oracle", r"~planner 'oracle' reads the ground-truth map"),
    ("planner", "bogus", r"~planner .bogus. is not a planner; set it to one of .*nearest"),
    ("planner_frequency", 0, r"~planner_frequency must be > 0 Hz"),
    ("planner_frequency", "fast", r"~planner_frequency must be a number"),
    ("progress_timeout", -1, r"~progress_timeout must be >= 0"),
    ("return_to_init", 3, r"~return_to_init must be true or false"),
    ("pose_source", "gps", r"~pose_source must be tf .* or odom"),
    ("robot_base_frame", "/base_link", r"~robot_base_frame must be a TF frame name without a leading '/'"),
    ("profile", "huge", r"~profile 'huge' is unknown"),
    ("planning_cell", -0.1, r"~planning_cell must be >= 0"),
    ("free_thresh", 0.9, r"~free_thresh .* < ~occupied_thresh"),
])
def test_bad_planner_params_name_the_param_and_the_fix(name, value, match):
    with pytest.raises(ParamError, match=match):
        PlannerParams.read(lambda n, d: value if n == name else d)


def test_bridge_params_and_map_are_checked():
    with pytest.raises(ParamError, match=r"~resolution 0.03 m must divide the map's cell of 0.4 m"):
        bridge_robot(BridgeParams(map=SMALL_OFFICE, resolution=0.03))
    with pytest.raises(ParamError, match=r"~start '0.1,0.1'.*wall"):
        bridge_robot(BridgeParams(map=SMALL_OFFICE, start="0.1,0.1"))
    with pytest.raises(ParamError, match=r"~start must be X,Y"):
        BridgeParams(start="1")
    with pytest.raises(ParamError, match=r"~map 'nowhere.yaml'"):
        bridge_robot(BridgeParams(map="nowhere.yaml"))
    with pytest.raises(ParamError, match=r"~pad must be ROWS,COLS"):
        BridgeParams(pad="a,b")
    b = BridgeParams()
    assert b.speed_mps == 2.0 and b.sensor_range_m == pytest.approx(20.0)  # the large profile's


def test_help_lists_the_parameters_without_ros(capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rospy", None)  # importing rospy would fail: --help must not
    assert main(["planner_node", "--help"]) == 0
    out = capsys.readouterr().out
    assert "~planner_frequency (default 1.0): Hz (explore_lite)" in out and "~use_move_base" in out


# ---------------------------------------------------------------------------- the driving robot


def robot(**kw) -> DrivingRobot:
    return DrivingRobot(load_map(SMALL_OFFICE), upsample=8, sensor_range_m=10.0, **kw)


def test_the_robot_drives_at_its_speed_and_scans_on_the_way():
    r = robot(speed_mps=2.0, scan_spacing_m=0.2)
    start = r.pose
    known = int((r.belief == FREE).sum())
    goal = (start[0], start[1] + 2.0)   # 2 m up the corridor the robot starts in
    assert r.drive_to(goal) == "" and r.state == "driving"
    moved = r.advance(0.5)
    assert moved == pytest.approx(1.0, abs=1e-6) and r.distance_m == pytest.approx(1.0, abs=1e-6)
    assert math.dist(start, r.pose) == pytest.approx(1.0, abs=0.05) and r.state == "driving"
    assert r.scans >= 1 + 5 and int((r.belief == FREE).sum()) >= known
    r.advance(5.0)
    assert r.state == "arrived" and math.dist(r.pose, goal) < 0.05
    assert r.distance_m == pytest.approx(2.0, abs=0.05)
    assert r.drive_to(goal) == "" and r.advance(1.0) == 0.0  # the same waypoint again: nothing to do


def test_waypoints_in_walls_or_without_a_known_route_are_refused():
    r = robot()
    h, w = r.free.shape
    wall = np.argwhere(~r.free)[0]
    wall_xy = (r.origin[0] + (wall[1] + 0.5) * r.resolution, r.origin[1] + (h - wall[0] - 0.5) * r.resolution)
    r.drive_to((r.pose[0], r.pose[1] + 1.0))
    r.advance(0.1)
    at = r.pose
    reason = r.drive_to(wall_xy)
    assert "not in free space" in reason and r.state == "refused" and r.refusals == 1
    assert r.advance(1.0) == 0.0 and r.pose == pytest.approx(at, abs=r.resolution)  # stopped
    assert "outside the map" in r.drive_to((-100.0, -100.0))
    # a free cell the robot has never seen, far from anything known: no route over known cells
    far = np.argwhere(r.free & (r.belief == UNKNOWN) & r.reachable)
    row, col = far[np.argmax(np.hypot(far[:, 0] - r.cell[1], far[:, 1] - r.cell[0]))]
    xy = (r.origin[0] + (col + 0.5) * r.resolution, r.origin[1] + (h - row - 0.5) * r.resolution)
    assert "no route over known free cells" in r.drive_to(xy) and r.refusals == 3


def test_a_waypoint_on_unknown_cells_is_reached_at_the_nearest_known_cell():
    r = robot(goal_tolerance_m=0.4)
    h = r.free.shape[0]
    known = r.belief == FREE
    edge = np.argwhere(r.free & (r.belief == UNKNOWN) & np.roll(known, 3, axis=0))  # 3 cells past known
    row, col = edge[0]
    xy = (r.origin[0] + (col + 0.5) * r.resolution, r.origin[1] + (h - row - 0.5) * r.resolution)
    assert r.drive_to(xy) == ""
    r.advance(60.0)
    assert r.state == "arrived" and math.dist(r.pose, xy) <= 0.4 + 1e-9


def test_the_published_grid_grows_and_carries_noise_only_when_asked():
    r = robot(seed=3)
    whole = r.published_grid()
    assert (whole.width, whole.height) == (r.free.shape[1], r.free.shape[0])
    grown = r.published_grid(grow=True, chunk_m=1.0)
    assert grown.width < whole.width and grown.height < whole.height
    # the cropped grid lies where the whole one does: same cells at the same metres
    ox = round((grown.origin[0] - whole.origin[0]) / r.resolution)
    oy = round((grown.origin[1] - whole.origin[1]) / r.resolution)
    assert np.array_equal(whole.data[oy:oy + grown.height, ox:ox + grown.width], grown.data)
    assert np.array_equal(r.published_grid(flip_fraction=0.0).data, whole.data)
    noisy = r.published_grid(flip_fraction=0.01)
    flipped = int((noisy.data != whole.data).sum())
    assert flipped == int(((whole.data != -1).sum()) * 0.01)


# ---------------------------------------------------------------------------- the planner node's core


def test_core_explores_through_map_messages_and_updates():
    """The node's loop without ROS: full maps when the published grid grows, patches otherwise."""
    r = bridge_robot(BridgeParams(map=SMALL_OFFICE, sensor_range=10.0))
    core = PlannerCore(PlannerParams(planner="nearest"))
    last = None
    t = 0.0
    for _ in range(400):
        grid = r.published_grid(grow=True)
        if last is None or last.data.shape != grid.data.shape or last.origin != grid.origin:
            core.map.set_map(grid_msg(grid, stamp=t))
        else:
            box = changed_box(last.data, grid.data)
            if box is not None:
                x, y, w, h = box
                core.map.apply_update(update_msg(x, y, grid.data[y:y + h, x:x + w], stamp=t))
        assert np.array_equal(core.map.grid().data, grid.data)
        last = grid
        act = core.step((*r.pose, r.yaw), t)
        if act.state != "exploring":
            break
        assert act.waypoint is not None and r.drive_to(act.waypoint) == ""
        for _ in range(10):
            r.advance(0.05)
        t += 0.5
    assert act.state == "done" and r.explored >= 0.99, (act.status, r.explored)
    assert core.map.info.updates > 10 and core.map.info.maps >= 2 and core.errors == 0
    geo = marker_geometry(core.engine, act.plan)
    assert len(geo["nodes"]) > 10 and geo["edges"].shape[1:] == (2, 2) and len(geo["goal"]) == 0


def test_core_pause_resume_and_move_base_goals():
    r = bridge_robot(BridgeParams(map=SMALL_OFFICE, sensor_range=10.0))
    core = PlannerCore(PlannerParams(use_move_base=True, goal_tolerance=0.4))
    assert core.step((*r.pose, 0.0), 0.0).state == "waiting"          # no map yet
    core.map.set_map(grid_msg(r.published_grid()))
    assert core.step(None, 0.0, "no transform").state == "waiting"
    first = core.step((*r.pose, 0.0), 1.0)
    assert first.state == "exploring" and first.goal is not None and first.goal[:2] == first.plan.goal
    again = core.step((*r.pose, 0.0), 1.5)
    assert again.state == "exploring" and again.goal is None           # the same goal is not re-sent
    core.goal_finished()                                               # move_base ended it
    assert core.step((*r.pose, 0.0), 2.0).goal is not None
    core.pause()
    stop = core.step((*r.pose, 0.0), 2.5)
    assert stop.state == "paused" and stop.cancel and stop.waypoint == pytest.approx(r.pose) and stop.goal is None
    held = core.step((*r.pose, 0.0), 3.0)
    assert held.state == "paused" and held.waypoint is None and not held.cancel
    assert json.loads(held.status)["paused"] is True
    core.resume()
    back = core.step((*r.pose, 0.0), 3.5)
    assert back.state == "exploring" and back.goal is not None          # sent again after a pause
    # done: the goal is cancelled, as explore_lite stops move_base
    known = np.where(r.free, FREE, 1).astype(np.uint8)
    core.map.set_map(grid_msg(OccupancyGrid.from_belief(known, r.resolution, r.origin)))
    done = core.step((*r.pose, 0.0), 4.0)
    assert done.state == "done" and done.cancel and done.waypoint is None


def test_parameters_are_typed_by_the_specs_one_rule():
    """A ROS parameter and a planner spec's setting are read by the same rule
    (``specs.typed_value``): text or a parameter server's value, the same answer."""
    from deepexplore.specs import parse_value, typed_value

    p = PlannerParams.read(lambda n, d: {"planner_frequency": "3", "return_to_init": "yes"}.get(n, d))
    assert p.planner_frequency == 3.0 and isinstance(p.planner_frequency, float) and p.return_to_init is True
    for text, value, kind in (("2", 2, int), ("yes", True, bool), ("1.5", 1.5, float)):
        assert typed_value(text, kind) == typed_value(value, kind) == parse_value(text, kind, "k")
    assert typed_value("1.5", int) is None and typed_value(1.5, int) is None and typed_value("maybe", bool) is None
    with pytest.raises(ParamError, match="~planner_frequency must be a finite number"):
        PlannerParams.read(lambda n, d: "inf" if n == "planner_frequency" else d)
