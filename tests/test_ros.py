"""The ROS 1 nodes in a closed loop through a real roscore on loopback (``pytest -m ros``).

A session fixture starts ``roscore -p PORT`` (a free port on 127.0.0.1, ROS_HOME and the logs in
a temporary directory) and this process joins it as a node to watch topics and call services.
Each test starts the simulator bridge (the fake robot) and the planner node as their own
processes (``python -m deepexplore.ros.sim_bridge`` / ``planner_node``, or ``roslaunch``) and
drives the exploration through topics alone: the robot's ground truth stays in the bridge,
whose ``~status`` reports the explored share.

Deselected by default (pyproject addopts); ``.ci/run`` runs them. Without ROS they fail (they
skip only where ``DEEPEXPLORE_ROS_OPTIONAL=1``): apt-get install ros-base python3-rospy ...
(see ``deepexplore.ros.APT_PACKAGES``).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import xmlrpc.client
from collections.abc import Callable
from pathlib import Path

import pytest

from deepexplore.ros import APT_PACKAGES, RosUnavailable, import_ros_module, import_rospy

pytestmark = [pytest.mark.ros, pytest.mark.filterwarnings("ignore::DeprecationWarning:rospy.*"),
              pytest.mark.filterwarnings("ignore::DeprecationWarning:dynamic_reconfigure.*")]

REPO = Path(__file__).resolve().parents[1]
SANDBOX = REPO.parent / "shared" / "maps" / "ros" / "tb3_sandbox.yaml"
OFFICE = "office:2:width_m=24,height_m=16,corridors_x=2,corridors_y=1"
# A fast fake robot (6 m/s, a 10 m lidar) and a planner at 4 Hz: 1.5 m per planning cycle, as
# a 0.5 m/s robot planning at 1/3 Hz; the explorations take 10-30 s of wall time each.
FAST = {"map": OFFICE, "speed": 6.0, "sensor_range": 10.0, "map_rate": 4.0, "scan_spacing": 0.3}
PLANNER = {"planner_frequency": 4.0}
DONE_SHARE = 0.99


def _rospy():
    try:
        rospy = import_rospy()
        for name in ("nav_msgs.msg", "map_msgs.msg", "std_srvs.srv", "std_msgs.msg", "visualization_msgs.msg",
                     "dynamic_reconfigure.client"):
            import_ros_module(name)
    except RosUnavailable as exc:
        if os.environ.get("DEEPEXPLORE_ROS_OPTIONAL") == "1":
            pytest.skip(f"ROS 1 is not installed (DEEPEXPLORE_ROS_OPTIONAL=1): {exc}")
        pytest.fail(f"{exc}\nThe ROS tests need ROS 1: apt-get install {' '.join(APT_PACKAGES)} "
                    f"(or set DEEPEXPLORE_ROS_OPTIONAL=1 to skip them)", pytrace=False)
    if shutil.which("roscore") is None:
        pytest.fail("rospy imports but roscore is not on PATH: apt-get install ros-base", pytrace=False)
    return rospy


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _stop(procs: list[subprocess.Popen], grace: float = 5.0) -> None:
    """SIGINT each process group (roslaunch and rospy shut down cleanly on it), SIGKILL what is
    left after ``grace`` seconds."""
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
    deadline = time.monotonic() + grace
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            p.wait(timeout=10)


class Ros:
    """The session's roscore, its environment and this process's rospy."""

    def __init__(self, rospy, env: dict[str, str], root: Path) -> None:
        self.rospy, self.env, self.root = rospy, env, root


@pytest.fixture(scope="session")
def ros(tmp_path_factory):
    rospy = _rospy()
    root = tmp_path_factory.mktemp("ros")
    port = _free_port()
    uri = f"http://127.0.0.1:{port}"
    env = dict(os.environ, ROS_MASTER_URI=uri, ROS_IP="127.0.0.1", ROS_HOSTNAME="127.0.0.1",
               ROS_HOME=str(root / "home"), ROS_LOG_DIR=str(root / "log"), PYTHONUNBUFFERED="1",
               ROS_PACKAGE_PATH=os.pathsep.join(filter(None, [str(REPO / "ros"), os.environ.get("ROS_PACKAGE_PATH")])),
               NUMBA_CACHE_DIR=os.environ.get("NUMBA_CACHE_DIR", str(REPO / ".numba_cache")),
               DEEPEXPLORE_PYTHON=sys.executable)
    log = open(root / "roscore.log", "wb")  # noqa: SIM115 - closed at teardown
    core = subprocess.Popen(["roscore", "-p", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    master = xmlrpc.client.ServerProxy(uri)
    deadline = time.monotonic() + 60
    while True:
        try:
            master.getPid("/deepexplore_test")
            break
        except OSError:
            if core.poll() is not None or time.monotonic() > deadline:
                _stop([core])
                log.close()
                pytest.fail(f"roscore -p {port} did not come up:\n{(root / 'roscore.log').read_text()[-3000:]}")
            time.sleep(0.2)
    saved = {k: os.environ.get(k) for k in ("ROS_MASTER_URI", "ROS_IP", "ROS_HOSTNAME", "ROS_HOME", "ROS_LOG_DIR")}
    os.environ.update({k: env[k] for k in saved})
    rospy.init_node("deepexplore_test", anonymous=True, disable_signals=True)
    try:
        yield Ros(rospy, env, root)
    finally:
        rospy.signal_shutdown("tests done")
        _stop([core], grace=10.0)
        log.close()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class Topic:
    """The messages of one topic, as they arrive."""

    def __init__(self, rospy, name: str, cls) -> None:
        self.lock = threading.Lock()
        self.msgs: list = []
        self.sub = rospy.Subscriber(name, cls, self._on, queue_size=50)

    def _on(self, msg) -> None:
        with self.lock:
            self.msgs.append(msg)

    @property
    def last(self):
        with self.lock:
            return self.msgs[-1] if self.msgs else None

    def json(self) -> dict | None:
        m = self.last
        return None if m is None else json.loads(m.data)

    def all_json(self) -> list[dict]:
        with self.lock:
            return [json.loads(m.data) for m in self.msgs]


class Loop:
    """One test's nodes: start them, watch their status, stop them (also on failure)."""

    def __init__(self, ros: Ros, name: str) -> None:
        self.ros, self.name = ros, name
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.topics: list[Topic] = []
        std = import_ros_module("std_msgs.msg")
        self.String = std.String
        for node in ("sim_bridge", "explore"):  # parameters left by an earlier test's nodes
            if ros.rospy.has_param("/" + node):
                ros.rospy.delete_param("/" + node)
        self.bridge = self.watch("/sim_bridge/status", std.String)
        self.planner = self.watch("/explore/status", std.String)

    def watch(self, topic: str, cls) -> Topic:
        t = Topic(self.ros.rospy, topic, cls)
        self.topics.append(t)
        return t

    def start(self, key: str, cmd: list[str]) -> subprocess.Popen:
        log = self.ros.root / f"{self.name}-{key}-{len(self.logs)}.log"
        self.logs[key] = log
        with open(log, "wb") as f:
            p = subprocess.Popen(cmd, env=self.ros.env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True,
                                 cwd=REPO)
        self.procs[key] = p
        return p

    def node(self, module: str, name: str, **params) -> subprocess.Popen:
        args = [f"_{k}:={json.dumps(v) if isinstance(v, bool) else v}" for k, v in params.items()]
        return self.start(name, [sys.executable, "-m", f"deepexplore.ros.{module}", f"__name:={name}", *args])

    def bridge_node(self, **params) -> subprocess.Popen:
        return self.node("sim_bridge", "sim_bridge", **{**FAST, **params})

    def planner_node(self, **params) -> subprocess.Popen:
        return self.node("planner_node", "explore", **{**PLANNER, **params})

    def tail(self) -> str:
        out = []
        for key, log in self.logs.items():
            text = log.read_text(errors="replace") if log.exists() else ""
            out.append(f"--- {key} ({log}):\n{text[-2500:]}")
        return "\n".join(out)

    def wait(self, what: str, pred: Callable[[], bool], timeout: float, alive: tuple[str, ...] = ()) -> None:
        deadline = time.monotonic() + timeout
        while not pred():
            for key in alive:
                rc = self.procs[key].poll()
                if rc is not None:
                    pytest.fail(f"{key} exited ({rc}) while waiting for {what}\n{self.tail()}")
            if time.monotonic() > deadline:
                pytest.fail(f"no {what} after {timeout:.0f} s; bridge {self.bridge.json()}\n"
                            f"planner {self.planner.json()}\n{self.tail()}")
            time.sleep(0.1)

    def explored(self) -> float:
        s = self.bridge.json()
        return 0.0 if s is None else float(s["explored"])

    def driven(self) -> float:
        s = self.bridge.json()
        return 0.0 if s is None else float(s["distance_m"])

    def planner_state(self) -> str:
        s = self.planner.json()
        return "" if s is None else s["state"]

    def explore_to_done(self, timeout: float = 150.0, alive: tuple[str, ...] = ("sim_bridge", "explore")) -> dict:
        """Wait until the planner says done and the bridge has seen >= 99 % of the reachable
        free space; a done that stays short of it fails at once, with both statuses."""
        done_since = [None]

        def finished() -> bool:
            if self.planner_state() != "done":
                done_since[0] = None
                return False
            if self.explored() >= DONE_SHARE:
                return True
            done_since[0] = done_since[0] or time.monotonic()
            if time.monotonic() - done_since[0] > 3.0:  # the bridge publishes its status at map_rate
                pytest.fail(f"the planner is done at {self.explored():.4f} of the reachable free space: "
                            f"{self.planner.json()}\nbridge {self.bridge.json()}")
            return False

        self.wait("exploration to done", finished, timeout, alive)
        status = self.planner.json()
        assert status["errors"] == 0, status
        return status

    def close(self) -> None:
        _stop(list(self.procs.values()), grace=2.0)  # rospy takes a second or two to unregister
        for t in self.topics:
            t.sub.unregister()


@pytest.fixture
def loop(ros, request):
    lp = Loop(ros, request.node.name.replace("[", "-").replace("]", ""))
    try:
        yield lp
    finally:
        lp.close()


# ---------------------------------------------------------------------------- closed loops


def test_closed_loop_explores_an_office_through_topics(ros, loop):
    """Bridge + planner (pose from TF, waypoints on /way_point, markers on) explore a generated
    office to done, and every output topic carries what docs/robot.md says."""
    geometry = import_ros_module("geometry_msgs.msg")
    vis = import_ros_module("visualization_msgs.msg")
    std = import_ros_module("std_msgs.msg")
    waypoints = loop.watch("/way_point", geometry.PointStamped)
    frontiers = loop.watch("/explore/frontiers", vis.MarkerArray)
    graph = loop.watch("/explore/graph", vis.MarkerArray)
    times = loop.watch("/explore/planning_time", std.Float64)
    t0 = time.monotonic()
    loop.bridge_node()
    loop.planner_node(visualize=True)
    status = loop.explore_to_done()
    wall = time.monotonic() - t0
    time.sleep(2.0)  # done stays done: no status of the whole run leaves it once reached
    states = [s["state"] for s in loop.planner.all_json()]
    assert set(states[states.index("done"):]) == {"done"}, states
    assert all(s["transition"]["why"] for s in loop.planner.all_json() if s.get("transition")), states
    bridge = loop.bridge.json()
    assert bridge["explored"] >= DONE_SHARE and bridge["refusals"] == 0, bridge
    assert bridge["waypoints"] >= 10 and bridge["distance_m"] > 20, bridge
    assert status["status"] == "done" and status["waypoint"] is None and "no reachable frontier" in status["reason"]
    assert status["map"]["resolution"] == pytest.approx(0.05) and status["map"]["maps"] >= 5
    wp = waypoints.last
    assert wp.header.frame_id == "map" and len(waypoints.msgs) >= bridge["waypoints"] - 5
    seconds = sorted(m.data for m in times.msgs)
    assert seconds and seconds[0] > 0.0 and seconds[len(seconds) // 2] < 0.2, seconds  # the first loads kernels
    names = {m.ns for a in graph.msgs for m in a.markers}
    assert names == {"nodes", "edges", "path", "goal"}
    assert any(len(m.points) > 10 for a in graph.msgs for m in a.markers if m.ns == "nodes")
    assert any(len(a.markers[0].points) > 0 for a in frontiers.msgs)
    print(f"office: {bridge['distance_m']:.1f} m, explored {bridge['explored']:.4f}, wall {wall:.1f} s")


@pytest.mark.skipif(not SANDBOX.exists(), reason="../shared/maps/ros/tb3_sandbox.yaml is absent")
def test_closed_loop_on_a_real_floor_with_map_updates(ros, loop):
    """The TurtleBot3 sandbox (a real map_server map at 0.05 m), the bridge sending /map_updates
    patches between full maps, at 2 m/s with a 10 m lidar. The start is the free cell at
    (-2, -0.5): from the map's own start (-0.43, -0.38) the engine stops at 96.7 % of the
    reachable space (a 0.4 m^2 pocket it sees no frontier to), and with a
    TurtleBot3's 3.5 m lidar at 99.0-99.3 %, completion matters of the engine, not of the ROS
    loop (tests/test_online.py and the engine's own benchmarks judge those)."""
    loop.bridge_node(map=str(SANDBOX), start="-2,-0.5", sensor_range=10.0, speed=2.0, publish_updates=True,
                     full_map_period=600.0)
    loop.planner_node()
    status = loop.explore_to_done()
    # the latched map, the full map sent when the planner subscribed to the updates, then patches
    assert status["map"]["maps"] <= 2 and status["map"]["updates"] >= 1, status


def test_pause_stops_the_robot_and_resume_finishes(ros, loop):
    """~pause (std_srvs/Empty) stops the robot where it is (its own position as the waypoint) and
    no waypoint follows; ~resume (std_msgs/Bool true, m-explore-ros2's topic) goes on to done.
    Pose from /state_estimation (pose_source odom)."""
    std = import_ros_module("std_msgs.msg")
    std_srvs = import_ros_module("std_srvs.srv")
    geometry = import_ros_module("geometry_msgs.msg")
    rospy = ros.rospy
    waypoints = loop.watch("/way_point", geometry.PointStamped)
    loop.bridge_node()
    loop.planner_node(pose_source="odom")
    loop.wait("15 m driven", lambda: loop.driven() >= 15.0, 90, ("sim_bridge", "explore"))
    rospy.wait_for_service("/explore/pause", timeout=10)
    rospy.ServiceProxy("/explore/pause", std_srvs.Empty)()
    loop.wait("the planner paused", lambda: loop.planner_state() == "paused", 10)
    time.sleep(1.0)  # the stop waypoint, then nothing
    before = loop.bridge.json()
    sent = len(waypoints.msgs)
    time.sleep(2.0)
    after = loop.bridge.json()
    assert after["distance_m"] == pytest.approx(before["distance_m"], abs=1e-6), (before, after)
    assert after["waypoints"] == before["waypoints"] and after["state"] in ("arrived", "idle"), (before, after)
    assert len(waypoints.msgs) == sent and after["explored"] < DONE_SHARE
    stop = waypoints.last.point  # the last waypoint is where the robot stood when paused: it stays there
    assert abs(stop.x - after["pose"][0]) < 0.2 and abs(stop.y - after["pose"][1]) < 0.2, (stop, after)
    pub = rospy.Publisher("/explore/resume", std.Bool, queue_size=1, latch=True)
    try:
        loop.wait("the planner resumed", lambda: (pub.publish(std.Bool(data=True)) or
                                                  loop.planner_state() not in ("paused", "")), 10)
        status = loop.explore_to_done()
    finally:
        pub.unregister()
    assert not status["paused"] and loop.bridge.json()["distance_m"] > after["distance_m"]


def test_a_growing_noisy_map_through_roslaunch_and_move_base(ros, loop):
    """``roslaunch deepexplore_ros sim.launch`` (the shipped launch files) with a map that grows
    (cropped to its known part, origin and size changing) and flips cells, the planner sending
    move_base goals (actionlib) to the bridge's move_base server instead of waypoints."""
    loop.start("roslaunch", ["roslaunch", "--wait", "deepexplore_ros", "sim.launch", f"map:={OFFICE}", "speed:=6.0",
                             "sensor_range:=10.0", "grow:=true", "flip_fraction:=0.0005", "use_move_base:=true",
                             "planner_frequency:=4.0", "output:=log"])
    loop.procs["sim_bridge"] = loop.procs["explore"] = loop.procs["roslaunch"]
    status = loop.explore_to_done(timeout=180.0)
    bridge = loop.bridge.json()
    assert bridge["goals"] >= 5 and bridge["waypoints"] == 0, bridge   # move_base only
    assert status["stats"]["rebuild: growth"] >= 1, status
    widths = [s["map"]["width"] for s in loop.planner.all_json() if s["map"]["width"]]
    assert widths[0] < widths[-1], widths[:3] + widths[-3:]


def test_killing_the_planner_mid_run_and_restarting_it_still_finishes(ros, loop):
    """SIGKILL the planner node half-way; the bridge keeps its latched map and its last waypoint;
    a fresh planner node (a new engine: no memory) picks up from the map and finishes. The
    bridge sends patches on /map_updates: the new node gets a full map when it subscribes."""
    loop.bridge_node(publish_updates=True, full_map_period=600.0)
    first = loop.planner_node()
    loop.wait("15 m driven", lambda: loop.driven() >= 15.0, 90, ("sim_bridge", "explore"))
    os.killpg(first.pid, signal.SIGKILL)
    first.wait(timeout=10)
    killed_at = loop.explored()
    cycles = loop.planner.json()["cycles"]
    assert killed_at < 0.95, killed_at  # mid-run
    time.sleep(1.0)
    loop.planner_node()
    loop.wait("the new planner's first status", lambda: loop.planner.json()["cycles"] < cycles, 60,
              ("sim_bridge", "explore"))
    status = loop.explore_to_done()
    assert status["map"]["maps"] >= 2 and status["map"]["updates"] >= 1, status


def test_bad_parameters_stop_the_node_with_the_fix(ros, loop):
    """A parameter from the command line (typed by rospy) that the node refuses: exit status 2
    and the fix on stderr and in the log (every check of every parameter: test_ros_convert.py)."""
    p = loop.planner_node(planner="oracle", planer_frequency=2.0)
    assert p.wait(timeout=90) == 2
    log = loop.logs["explore"].read_text()
    assert "error: ~planner 'oracle' reads the ground-truth map" in log and "set ~planner to one of" in log
    assert "~planer_frequency is not a parameter of this node" in log  # a typo is named, not ignored


# ---------------------------------------------------------------------------- a scripted robot
# The tests below drive the planner node alone: this process publishes the map, the TF and the
# odometry (or stops them), so that a state the loop with the bridge reaches only by chance
# (a pose jump, a stale transform, an abort) happens at once and every time.

RES = 0.05
BASE = "fake_base"  # the scripted robot's frame, apart from the bridge's base_link


def two_rooms(reveal_m: float = 0.0):
    """A 12 m x 6 m map (0.05 m, ROS row order) of two rooms parted by a full wall at x = 6 m:
    room A (x < 6) all known free, room B known free from 6 to 8 m (+ ``reveal_m``), unknown
    beyond. From A no frontier is reachable (done); from B the frontier at 8 m is."""
    import numpy as np

    w, h = int(12 / RES), int(6 / RES)
    data = np.full((h, w), -1, dtype=np.int8)
    known = int((8.0 + reveal_m) / RES)
    data[:, :known] = 0
    data[0, :known] = data[-1, :known] = 100
    data[:, 0] = 100
    data[:, int(6 / RES) - 1:int(6 / RES) + 1] = 100
    return data


class FakeRobot:
    """Publishes ``/map`` (latched), TF ``map -> fake_base`` and ``/fake_odom`` at 20 Hz from this
    process; ``pose``, ``tf_on`` and ``odom_on`` change what goes out."""

    def __init__(self, ros: Ros, data, origin=(0.0, 0.0), map_topic: str = "/map") -> None:
        self.rospy = rospy = ros.rospy
        nav = import_ros_module("nav_msgs.msg")
        geometry = import_ros_module("geometry_msgs.msg")
        tf2_ros = import_ros_module("tf2_ros")
        self.nav, self.geometry = nav, geometry
        self.pub_map = rospy.Publisher(map_topic, nav.OccupancyGrid, queue_size=1, latch=True)
        self.pub_odom = rospy.Publisher("/fake_odom", nav.Odometry, queue_size=5)
        self.tf = tf2_ros.TransformBroadcaster()
        self.pose = (3.0, 3.0)
        self.tf_on = self.odom_on = True
        self.publish_map(data, origin)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def publish_map(self, data, origin=(0.0, 0.0), yaw: float = 0.0) -> None:
        import math

        msg = self.nav.OccupancyGrid()
        msg.header.stamp, msg.header.frame_id = self.rospy.Time.now(), "map"
        msg.info.resolution = RES
        msg.info.height, msg.info.width = data.shape
        msg.info.origin.position.x, msg.info.origin.position.y = origin
        msg.info.origin.orientation.z, msg.info.origin.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
        msg.data = data.ravel().tolist()
        self.pub_map.publish(msg)

    def _run(self) -> None:
        while not self._stop.wait(0.05):
            now = self.rospy.Time.now()
            x, y = self.pose
            if self.tf_on:
                t = self.geometry.TransformStamped()
                t.header.stamp, t.header.frame_id, t.child_frame_id = now, "map", BASE
                t.transform.translation.x, t.transform.translation.y = x, y
                t.transform.rotation.w = 1.0
                self.tf.sendTransform(t)
            if self.odom_on:
                o = self.nav.Odometry()
                o.header.stamp, o.header.frame_id, o.child_frame_id = now, "map", BASE
                o.pose.pose.position.x, o.pose.pose.position.y = x, y
                o.pose.pose.orientation.w = 1.0
                self.pub_odom.publish(o)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for pub in (self.pub_map, self.pub_odom):
            pub.unregister()


@pytest.fixture
def fake(ros):
    robots: list[FakeRobot] = []

    def make(data, **kw) -> FakeRobot:
        robots.append(FakeRobot(ros, data, **kw))
        return robots[-1]

    try:
        yield make
    finally:
        for r in robots:
            r.close()


def test_done_is_final_until_the_map_really_changes(ros, loop, fake):
    """Done in room A; the pose then jumps into room B (the map unchanged), where the engine
    would explore again (the flap of issue 34: SLAM moving the pose into an inflated obstacle):
    the node stays done, says why, and publishes no waypoint. A map that reveals 2 m x 6 m of
    room B reopens the exploration, and the transition names the new area."""
    geometry = import_ros_module("geometry_msgs.msg")
    waypoints = loop.watch("/way_point", geometry.PointStamped)
    robot = fake(two_rooms())
    loop.planner_node(robot_base_frame=BASE)
    loop.wait("done in room A", lambda: loop.planner_state() == "done", 60, ("explore",))
    first = loop.planner.json()
    assert first["transition"]["to"] == "done" and "no reachable frontier" in first["transition"]["why"], first
    robot.pose = (7.0, 3.0)  # room B: its frontier at 8 m is reachable from here
    cycles = first["cycles"]
    loop.wait("8 cycles in room B", lambda: loop.planner.json()["cycles"] >= cycles + 8, 20, ("explore",))
    kept = loop.planner.json()
    assert kept["state"] == "done" and kept["waypoint"] is None, kept
    assert "done is kept: the engine says exploring" in kept["reason"] and "m^2 of the map is new" in kept["reason"]
    assert not waypoints.msgs and kept["transitions"] == first["transitions"], kept
    robot.publish_map(two_rooms(reveal_m=2.0))
    loop.wait("exploring again", lambda: loop.planner_state() == "exploring", 20, ("explore",))
    reopened = loop.planner.json()
    tr = reopened["transition"]
    assert tr["from"] == "done" and tr["to"] == "exploring" and "the map gained 12.0" in tr["why"], tr
    loop.wait("a waypoint", lambda: bool(waypoints.msgs), 10, ("explore",))
    states = [s["state"] for s in loop.planner.all_json()]
    first_done = states.index("done")
    assert set(states[first_done:states.index("exploring", first_done)]) == {"done"}, states
    assert "state done -> exploring: the map gained" in loop.logs["explore"].read_text()


def test_a_stale_pose_gives_waiting_and_no_waypoint(ros, loop, fake):
    """Two planner nodes on one scripted robot, one on TF and one on odometry; both explore.
    The TF and the odometry stop: past ~transform_tolerance both say waiting, with the age, and
    publish no waypoint; both come back when the pose does."""
    geometry = import_ros_module("geometry_msgs.msg")
    std = import_ros_module("std_msgs.msg")
    robot = fake(two_rooms())
    robot.pose = (7.0, 3.0)
    wp_tf = loop.watch("/way_point", geometry.PointStamped)
    wp_odom = loop.watch("/wp_odom", geometry.PointStamped)
    odom_status = loop.watch("/explore_odom/status", std.String)
    loop.planner_node(robot_base_frame=BASE, transform_tolerance=0.5)
    loop.node("planner_node", "explore_odom", planner_frequency=4.0, pose_source="odom", odom_topic="/fake_odom",
              waypoint_topic="/wp_odom", transform_tolerance=0.5)

    def states() -> tuple[str, str]:
        s = odom_status.json()
        return loop.planner_state(), "" if s is None else s["state"]

    both = ("explore", "explore_odom")
    loop.wait("both exploring", lambda: states() == ("exploring", "exploring") and wp_tf.msgs and wp_odom.msgs,
              90, both)
    robot.tf_on = robot.odom_on = False
    loop.wait("both waiting", lambda: states() == ("waiting", "waiting"), 10, both)
    sent = len(wp_tf.msgs), len(wp_odom.msgs)
    tf_reason, odom_reason = loop.planner.json()["reason"], odom_status.json()["reason"]
    assert "the latest transform map -> fake_base is" in tf_reason and "~transform_tolerance 0.5 s" in tf_reason
    assert "the odometry on /fake_odom is" in odom_reason and "s old" in odom_reason, odom_reason
    time.sleep(1.5)
    assert (len(wp_tf.msgs), len(wp_odom.msgs)) == sent and states() == ("waiting", "waiting")
    robot.tf_on = robot.odom_on = True
    loop.wait("both exploring again", lambda: states() == ("exploring", "exploring"), 10, both)
    loop.wait("new waypoints", lambda: len(wp_tf.msgs) > sent[0] and len(wp_odom.msgs) > sent[1], 10, both)


def test_an_aborted_move_base_goal_is_blacklisted(ros, loop, fake):
    """A move_base action server (here, in this process) that aborts every goal: each aborted
    goal is blacklisted (explore_lite's rule) and never sent again (no later goal within
    ~goal_tolerance of it); once the whole frontier is given up on, the node is done."""
    import math

    actionlib = import_ros_module("actionlib")
    mb = import_ros_module("move_base_msgs.msg")
    goals: list[tuple[float, float]] = []
    server = actionlib.SimpleActionServer("/abort_mb", mb.MoveBaseAction, auto_start=False)

    def on_goal() -> None:
        g = server.accept_new_goal().target_pose.pose.position
        goals.append((g.x, g.y))
        server.set_aborted(mb.MoveBaseResult(), "no path to the goal (test server)")

    server.register_goal_callback(on_goal)
    server.start()
    robot = fake(two_rooms())
    robot.pose = (7.0, 3.0)  # room B, its frontier at x = 8 m, 6 m long
    loop.planner_node(robot_base_frame=BASE, use_move_base=True, move_base_action="abort_mb", publish_waypoint=False)
    loop.wait("3 aborted goals", lambda: len(goals) >= 3, 90, ("explore",))
    loop.wait("done: every frontier goal given up", lambda: loop.planner_state() == "done", 60, ("explore",))
    status = loop.planner.json()
    assert status["stats"]["blacklisted"] >= len(goals) and status["move_base"]["aborted"] == len(goals), status
    assert status["move_base"]["last"]["text"] == "no path to the goal (test server)", status
    assert "blacklisted" in status["reason"], status
    for i, g in enumerate(goals):
        for later in goals[i + 1:]:
            assert math.dist(g, later) > 0.4, goals  # never sent again (~goal_tolerance)
    assert "move_base aborted the goal" in loop.logs["explore"].read_text()


SLEEPY = """
import sys, time
import deepexplore.online.engine as engine
make = engine.make_planner

def sleepy(spec):  # the configured planner, sleeping SLEEP s in every decision
    planner = make(spec)
    decide = planner.plan
    planner.plan = lambda state: (time.sleep(SLEEP), decide(state))[1]
    return planner

engine.make_planner = sleepy
from deepexplore.ros.planner_node import main
sys.exit(main())
"""


def test_a_slow_planner_keeps_the_status_at_its_rate_and_warns(ros, loop, fake):
    """A planner that sleeps 3 s in every decision, the node at 4 Hz with a 1 s budget: ~status
    goes on at about its rate while the cycle runs, says the planner is deciding and for how
    long, the log warns past the budget, and the waypoint still comes when the cycle ends."""
    geometry = import_ros_module("geometry_msgs.msg")
    waypoints = loop.watch("/way_point", geometry.PointStamped)
    robot = fake(two_rooms())
    robot.pose = (7.0, 3.0)
    loop.start("explore", [sys.executable, "-c", SLEEPY.replace("SLEEP", "3.0"), "__name:=explore",
                           "_planner_frequency:=4.0", "_planning_budget:=1.0", f"_robot_base_frame:={BASE}"])

    def deciding() -> bool:
        s = loop.planner.json()
        return bool(s and s.get("planning", {}).get("busy") and "planner is deciding" in s["planning"]["activity"])

    loop.wait("a status while the planner decides", deciding, 90, ("explore",))
    n0, t0 = len(loop.planner.msgs), time.monotonic()
    time.sleep(2.0)
    busy = [s for s in loop.planner.all_json()[n0:] if s.get("planning", {}).get("busy")]
    rate = len(loop.planner.msgs[n0:]) / (time.monotonic() - t0)
    assert rate >= 2.0 and len(busy) >= 4, (rate, busy[-1:])  # 4 Hz, less what the 2 shared cores cost
    over = [s for s in busy if s["planning"]["over_budget"]]
    assert over and over[-1]["planning"]["busy_s"] > 1.0 and over[-1]["planning"]["budget_s"] == 1.0, busy[-1]
    loop.wait("a waypoint after the slow decision", lambda: bool(waypoints.msgs), 30, ("explore",))
    loop.wait("the budget warning", lambda: "~planning_budget 1 s" in loop.logs["explore"].read_text(), 10)
    log = loop.logs["explore"].read_text()
    assert "has run" in log and "now: the nearest planner is deciding" in log, log[-2000:]


def test_a_rejected_map_shows_in_the_status(ros, loop, fake):
    """A rotated map first: waiting, and the status says the map was rejected and why. A good
    map: exploring. A rotated one again: the node plans on the good one, and the status says so."""
    robot = fake(two_rooms())
    robot.pose = (7.0, 3.0)
    robot.publish_map(two_rooms(), yaw=0.3)
    loop.planner_node(robot_base_frame=BASE)
    loop.wait("a status", lambda: loop.planner.json() is not None, 90, ("explore",))
    s = loop.planner.json()
    assert s["state"] == "waiting" and s["map"]["rejected"] == 1 and s["map"]["maps"] == 0, s
    assert "the last one was rejected (map: the grid's origin has yaw 0.3 rad" in s["reason"], s["reason"]
    robot.publish_map(two_rooms())
    loop.wait("exploring on the good map", lambda: loop.planner_state() == "exploring", 30, ("explore",))
    robot.publish_map(two_rooms(), yaw=0.3)
    loop.wait("the second rejection", lambda: loop.planner.json()["map"]["rejected"] == 2, 10, ("explore",))
    s = loop.planner.json()
    assert s["state"] == "exploring" and s["map"]["rejected_last"], s
    assert "the newest map on /map was rejected (map: the grid's origin has yaw" in s["reason"], s["reason"]
    assert "planning on the one before" in s["reason"]


def _odd_cell_map(root: Path) -> Path:
    """A map_server map at 0.04491 m (a hospital plan's cell, which 0.05 m does not divide): a
    9 m x 5 m floor, walls around, an inner wall at x = 4 m with a 1.2 m door."""
    import numpy as np

    res = 0.04491
    h, w = int(5.0 / res), int(9.0 / res)
    img = np.full((h, w), 254, dtype=np.uint8)  # free (image rows: top first)
    img[:2, :] = img[-2:, :] = img[:, :2] = img[:, -2:] = 0
    wall = int(4.0 / res)
    img[:, wall:wall + 2] = 0
    door = slice(h // 2 - int(0.6 / res), h // 2 + int(0.6 / res))
    img[door, wall:wall + 2] = 254
    pgm = root / "odd_cell.pgm"
    pgm.write_bytes(f"P5\n{w} {h}\n255\n".encode() + img.tobytes())
    yaml = root / "odd_cell.yaml"
    yaml.write_text(f"image: {pgm.name}\nresolution: {res}\norigin: [0.0, 0.0, 0.0]\nnegate: 0\n"
                    "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    return yaml


def test_launch_arguments_an_odd_map_cell_and_runtime_parameters(ros, loop):
    """``sim.launch`` with the arguments users reach for, on a map whose 0.04491 m cell 0.05 m
    does not divide (the bridge publishes at the map's own cell instead of stopping); the
    exploration finishes; then dynamic_reconfigure slows the running planner from 4 Hz to 1 Hz."""
    yaml = _odd_cell_map(ros.root)
    loop.start("roslaunch", ["roslaunch", "--wait", "deepexplore_ros", "sim.launch", f"map:={yaml}", "start:=1.0,1.0",
                             "speed:=6.0", "sensor_range:=10.0", "planner_frequency:=4.0", "robot_radius:=0.25",
                             "profile:=large", "transform_tolerance:=0.6", "goal_tolerance:=0.5", "output:=log"])
    loop.procs["sim_bridge"] = loop.procs["explore"] = loop.procs["roslaunch"]
    status = loop.explore_to_done(timeout=150.0)
    bridge = loop.bridge.json()
    assert bridge["cell_size_m"] == pytest.approx(0.04491) and status["map"]["resolution"] == pytest.approx(0.04491)
    get = ros.rospy.get_param
    assert (get("/explore/robot_radius"), get("/sim_bridge/robot_radius"), get("/explore/transform_tolerance"),
            get("/explore/goal_tolerance"), get("/explore/profile")) == (0.25, 0.25, 0.6, 0.5, "large")

    def cycles_per_s(seconds: float) -> float:
        c0, t0 = loop.planner.json()["cycles"], time.monotonic()
        time.sleep(seconds)
        return (loop.planner.json()["cycles"] - c0) / (time.monotonic() - t0)

    fast = cycles_per_s(2.0)
    client = import_ros_module("dynamic_reconfigure.client").Client("/explore", timeout=20)
    client.update_configuration({"planner_frequency": 1.0})
    time.sleep(1.5)  # the cycle running at the change ends at the old rate
    slow = cycles_per_s(4.0)
    client.close()
    assert fast >= 2.5 and slow <= 1.3, (fast, slow)
    assert get("/explore/planner_frequency") == 1.0
    assert loop.planner_state() == "done"
    text = loop.logs["roslaunch"].read_text() + "".join(p.read_text() for p in (ros.root / "log").rglob("explore*.log"))
    assert "parameters changed at runtime: {'planner_frequency': 1.0}" in text


KEEP_OUT = (3.8, 4.7, 0.0, 4.7)  # x0, x1, y0, y1 (m): the keep-out zone with its inscribed rim


def keep_out_costmap():
    """A move_base-style global costmap (0.05 m, ROS row order) of a 10 m x 6 m room: known up
    to x = 8 m (costs 0, and 1-98 around obstacles: inflation), unknown beyond. A keep-out zone
    (lethal 100 from x 4 to 4.5 m, y 0 to 4.5 m; inscribed 99 for 0.2 m around it; cost 60 for
    0.3 m more) stands between the robot at (2, 1.5) and the frontier, which is reachable only
    around the zone's top."""
    import numpy as np

    w, h = int(10 / RES), int(6 / RES)
    xs = (np.arange(w) + 0.5) * RES
    ys = (np.arange(h) + 0.5) * RES
    X, Y = np.meshgrid(xs, ys)
    dx = np.maximum(np.maximum(4.0 - X, X - 4.5), 0)
    dy = np.maximum(Y - 4.5, 0)
    d = np.hypot(dx, dy)  # distance to the lethal block
    cost = np.zeros((h, w), dtype=np.int8)
    cost[d < 0.5] = 60
    cost[d < 0.2] = 99
    cost[d == 0] = 100
    cost[:2, :] = cost[-2:, :] = cost[:, :2] = 100
    cost[2:4, :] = np.maximum(cost[2:4, :], 40)  # the walls' inflation
    cost[-4:-2, :] = np.maximum(cost[-4:-2, :], 40)
    cost[:, int(8 / RES):] = -1
    return cost


def test_a_costmap_keep_out_zone_is_never_planned_through(ros, loop, fake):
    """``~map_type costmap`` on a costmap topic: the costs 1-98 are free space (no false frontier
    along the inflation: every frontier cell is on the real frontier at x = 8 m), and the
    inscribed and lethal cells of a keep-out zone block. The scripted robot jumps to each
    waypoint; it gets past the zone, around its top, and no waypoint and no point of any
    planned path lies in the zone."""
    import numpy as np

    geometry = import_ros_module("geometry_msgs.msg")
    vis = import_ros_module("visualization_msgs.msg")
    waypoints = loop.watch("/way_point", geometry.PointStamped)
    graph = loop.watch("/explore/graph", vis.MarkerArray)
    frontiers = loop.watch("/explore/frontiers", vis.MarkerArray)
    robot = fake(keep_out_costmap(), map_topic="/costmap")
    robot.pose = (2.0, 1.5)
    loop.planner_node(robot_base_frame=BASE, costmap_topic="/costmap", map_type="costmap", visualize=True)

    def follow() -> bool:
        w = waypoints.last
        if w is not None:
            robot.pose = (w.point.x, w.point.y)
        return robot.pose[0] > 5.0

    loop.wait("the robot past the keep-out zone", follow, 90, ("explore",))
    status = loop.planner.json()
    assert status["state"] == "exploring" and status["errors"] == 0, status
    cells = np.array([(p.x, p.y) for a in frontiers.msgs for m in a.markers for p in m.points])
    assert len(cells) and cells[:, 0].min() > 7.8, cells[cells[:, 0] <= 7.8][:5]  # no false frontier

    def inside(x: float, y: float) -> bool:
        x0, x1, y0, y1 = KEEP_OUT
        return x0 < x < x1 and y0 <= y < y1

    paths = [m.points for a in graph.msgs for m in a.markers if m.ns == "path" and len(m.points) > 1]
    assert paths
    for pts in paths:
        for a, b in zip(pts, pts[1:], strict=False):
            for t in np.linspace(0.0, 1.0, 40):
                x, y = a.x + t * (b.x - a.x), a.y + t * (b.y - a.y)
                assert not inside(x, y), f"the path passes ({x:.2f}, {y:.2f}) in the keep-out zone"
    visited = [(w.point.x, w.point.y) for w in waypoints.msgs]
    assert not [p for p in visited if inside(*p)], visited
    assert any(y > KEEP_OUT[3] for _, y in visited), visited  # around the zone's top


# ---------------------------------------------------------------------------- RViz and bags


def _subscribers(ros: Ros) -> dict[str, list[str]]:
    master = xmlrpc.client.ServerProxy(ros.env["ROS_MASTER_URI"])
    _code, _msg, (_pubs, subs, _srvs) = master.getSystemState("/deepexplore_test")
    return {topic: nodes for topic, nodes in subs}


@pytest.mark.skipif(shutil.which("rviz") is None or shutil.which("Xvfb") is None,
                    reason="RViz or Xvfb is not installed (bash scripts/ros_deps.sh --rviz)")
def test_sim_launch_opens_rviz_on_the_shipped_config(ros, loop):
    """``sim.launch rviz:=true`` under Xvfb (software GL): RViz starts on ros/rviz/explore.rviz
    and its displays subscribe to the map, the markers, the waypoint and the odometry."""
    xvfb = subprocess.Popen(["Xvfb", "-displayfd", "1", "-screen", "0", "1400x900x24", "-nolisten", "tcp"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        display = xvfb.stdout.readline().decode().strip()
        assert display.isdigit(), f"Xvfb gave no display number: {display!r}"
        env = dict(loop.ros.env, DISPLAY=f":{display}", LIBGL_ALWAYS_SOFTWARE="1")
        log = ros.root / "rviz-roslaunch.log"
        with open(log, "wb") as f:
            loop.procs["roslaunch"] = subprocess.Popen(
                ["roslaunch", "--wait", "deepexplore_ros", "sim.launch", "rviz:=true", "output:=log"], env=env,
                stdout=f, stderr=subprocess.STDOUT, start_new_session=True, cwd=REPO)
        loop.logs["roslaunch"] = log
        loop.procs["sim_bridge"] = loop.procs["explore"] = loop.procs["roslaunch"]
        wanted = {"/map", "/explore/frontiers", "/explore/graph", "/way_point", "/state_estimation"}
        loop.wait("RViz's subscriptions", lambda: all("/rviz" in _subscribers(ros).get(t, []) for t in wanted), 90,
                  ("roslaunch",))
        loop.wait("a plan to show", lambda: loop.planner_state() == "exploring", 60, ("roslaunch",))
    finally:
        _stop([xvfb])


def test_bag_launch_plans_on_a_recorded_run(ros, loop):
    """Record a short run of the bridge and the planner with rosbag, then play it through
    ``bag.launch``: the bag's clock drives the new planner node (use_sim_time), which plans on
    the recorded map stream and TF and publishes its waypoints on its own topic, stamped in the
    bag's time."""
    rosbag = pytest.importorskip("rosbag")
    geometry = import_ros_module("geometry_msgs.msg")
    bag = ros.root / "run.bag"
    loop.bridge_node()
    loop.planner_node()
    loop.start("record", ["rosbag", "record", "-O", str(bag), "/map", "/map_updates", "/tf", "/tf_static",
                          "/state_estimation", "/way_point"])
    loop.wait("15 m driven", lambda: loop.driven() >= 15.0, 90, ("sim_bridge", "explore", "record"))
    time.sleep(1.0)
    _stop([loop.procs.pop(k) for k in ("record", "explore", "sim_bridge")])
    with rosbag.Bag(str(bag)) as b:
        t0, t1 = b.get_start_time(), b.get_end_time()
        assert b.get_message_count("/map") >= 3 and b.get_message_count("/way_point") >= 3
    waypoints = loop.watch("/explore/way_point", geometry.PointStamped)
    played = loop.watch("/way_point", geometry.PointStamped)  # the bag's own: not played
    with loop.planner.lock:
        loop.planner.msgs.clear()  # the recording planner's last (latched) status

    def replayed_exploring() -> bool:
        s = loop.planner.json()
        return bool(s and s["state"] == "exploring" and t0 - 1.0 <= s["state_since"] <= t1 + 1.0)

    try:
        loop.start("roslaunch", ["roslaunch", "--wait", "deepexplore_ros", "bag.launch", f"bag:={bag}",
                                 "planner_frequency:=4.0", "output:=log"])
        loop.procs["explore"] = loop.procs["roslaunch"]
        loop.wait("the replayed planner exploring, in the bag's time", replayed_exploring, 90, ("roslaunch",))
        loop.wait("its waypoints", lambda: len(waypoints.msgs) >= 3, 30, ("roslaunch",))
        stamps = [w.header.stamp.to_sec() for w in waypoints.msgs]
        assert all(t0 - 1.0 <= t <= t1 + 1.0 for t in stamps), (t0, t1, stamps)  # the bag's clock
        status = loop.planner.json()
        assert status["map"]["maps"] >= 1 and status["errors"] == 0 and not played.msgs, status
    finally:
        _stop([loop.procs.pop("roslaunch")])
        if ros.rospy.has_param("/use_sim_time"):
            ros.rospy.delete_param("/use_sim_time")  # else every later node waits for a /clock
