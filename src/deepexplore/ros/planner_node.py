"""The ROS 1 planner node: the robot's map and pose in, ``/way_point`` (or move_base goals) out.

Run ``python -m deepexplore.ros.planner_node [_param:=value ...] [__name:=explore]`` (or the
``deepexplore-ros-planner`` script, or ``roslaunch deepexplore_ros explore.launch``); the topics,
parameters and frames are in docs/robot.md. ``--help`` lists the parameters without ROS.

A thin shell: :class:`PlannerCore` (no ROS) holds the map (``/map`` plus ``/map_updates``
patches), the pause state and the move_base goal bookkeeping, and calls
:meth:`ExplorationEngine.update <deepexplore.online.engine.ExplorationEngine.update>` once per
cycle; :class:`PlannerNode` only moves messages in and out of it.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from deepexplore.online.engine import ExplorationEngine
from deepexplore.online.engine_config import Plan
from deepexplore.ros import import_ros_module, reconfigure
from deepexplore.ros.convert import MapState, map_change_m2, plan_status, pose2d, quaternion_of_yaw, yaw_of_quaternion
from deepexplore.ros.node import run_node
from deepexplore.ros.params import ParamError, PlannerParams
from deepexplore.sensing.occupancy import OccupancyGrid


@dataclass
class Actions:
    """What one cycle asks the node to do.

    ``state``: the engine's status (exploring, done, stuck) or the node's own (paused,
    waiting: no map or no pose yet, or a stale one; error: the engine raised). ``waypoint``:
    publish it on ``~waypoint_topic``. ``goal``: (x, y, yaw) to send to move_base (only when it
    changed or the last one ended). ``cancel``: cancel the move_base goal. ``status``: the
    ``~status`` JSON (``doc``, as a dict); ``reason``: the plan's reason, or why there is no plan.
    ``transition``: set when the state changed in this cycle (``from``, ``to``, ``why``, ``t``).
    """

    state: str
    status: str
    reason: str = ""
    plan: Plan | None = None
    waypoint: tuple[float, float] | None = None
    goal: tuple[float, float, float] | None = None
    cancel: bool = False
    doc: dict = field(default_factory=dict)
    transition: dict | None = None


#: actionlib_msgs/GoalStatus codes -> the names ``~status`` uses for a finished move_base goal.
GOAL_OUTCOMES = {2: "preempted", 3: "succeeded", 4: "aborted", 5: "rejected", 8: "recalled", 9: "lost"}
#: The outcomes that mean move_base could not reach the goal: blacklisted, never sent again.
FAILED_OUTCOMES = ("aborted", "rejected")


@dataclass
class _Done:
    """The exploration ended: the map it ended on and why."""

    grid: OccupancyGrid
    reason: str
    stamp: float


class PlannerCore:
    """The node without ROS: feed it maps (:attr:`map`), call :meth:`step` with the pose.

    **Done is final** unless the map really changes: once the engine says done, the state stays
    done (no waypoint, move_base cancelled) while the map has gained less than
    ``~reopen_area`` m^2 of new knowledge since (:func:`~deepexplore.ros.convert.map_change_m2`).
    The engine can otherwise leave done without any new knowledge: a pose that SLAM moves into
    an inflated obstacle is snapped to another free cell, from which a frontier the disc robot
    could not reach before is reachable, or an old blacklist entry expires. Every state change
    is recorded with why (``transition`` in the status, a log line in the node).
    """

    def __init__(self, params: PlannerParams, engine: ExplorationEngine | None = None) -> None:
        self.params = params
        self.engine = engine if engine is not None else ExplorationEngine(params.engine_config())
        self.map = MapState(*params.map_thresholds)
        self.paused = bool(params.start_paused)
        self._stop_pending = False
        self._goal_sent: tuple[float, float, float] | None = None
        self._goal_active = False
        self._lock = threading.Lock()
        self._done: _Done | None = None
        self._failed: list[tuple[float, float]] = []  # goals move_base gave up on, for the engine's blacklist
        self.goal_counts: dict[str, int] = {"sent": 0}
        self.last_goal: dict | None = None
        self.state = "waiting"
        self.state_since = 0.0
        self.transitions: deque[dict] = deque(maxlen=20)
        self.errors = 0
        self.cycles = 0
        self.activity = "idle"  # what this cycle is doing, for a ~status published while it runs
        planner = self.engine.planner
        decide, name = planner.plan, getattr(planner, "name", params.planner)

        def plan(state):
            self.activity = f"the {name} planner is deciding (the grid, frontiers and graph are up to date)"
            return decide(state)

        planner.plan = plan  # the engine calls its planner's plan(): this says when the decision starts

    # ------------------------------------------------------------------ commands (any thread)
    def pause(self) -> None:
        """Stop exploring: the next cycle stops the robot (cancels the goal, or publishes its own
        position as the waypoint) and no waypoint follows until :meth:`resume`."""
        with self._lock:
            if not self.paused:
                self.paused = True
                self._stop_pending = True

    def resume(self) -> None:
        with self._lock:
            self.paused = False
            self._stop_pending = False
            self._goal_sent = None  # send the goal again

    def goal_finished(self, outcome: str = "succeeded", goal: Sequence[float] | None = None,
                      text: str = "") -> None:
        """move_base reached a terminal state for ``goal`` (default: the goal last sent).
        ``outcome`` is the state's name (:data:`GOAL_OUTCOMES`); an ``aborted`` or ``rejected``
        goal is blacklisted in the engine at the next cycle (explore_lite does the same), so it
        is not sent again. Safe from actionlib's threads."""
        with self._lock:
            self._goal_active = False
            self.goal_counts[outcome] = self.goal_counts.get(outcome, 0) + 1
            where = goal if goal is not None else self._goal_sent
            self.last_goal = {"goal": None if where is None else [float(where[0]), float(where[1])],
                              "outcome": outcome, "text": text}
            if outcome in FAILED_OUTCOMES and where is not None:
                self._failed.append((float(where[0]), float(where[1])))

    # ------------------------------------------------------------------ one cycle
    def step(self, pose: Sequence[float] | None, stamp: float, why_no_pose: str = "") -> Actions:
        """One planning cycle at time ``stamp`` (seconds) with the robot's ``pose`` ((x, y[, yaw])
        in the map's frame, or None with ``why_no_pose``)."""
        self.cycles += 1
        with self._lock:
            paused, stop = self.paused, self._stop_pending
            self._stop_pending = False
        grid = self.map.grid()
        if paused:
            cancel = stop and self.params.use_move_base and self._goal_active
            if cancel:
                self._goal_active = False
                self._goal_sent = None
            wp = (float(pose[0]), float(pose[1])) if stop and pose is not None else None
            return self._actions("paused", None, stamp, waypoint=wp, cancel=cancel,
                                 reason="call ~resume to continue")
        if grid is None:
            info = self.map.info
            topic = self.params.costmap_topic
            why = (f"no usable map on {topic} yet: the last one was rejected ({info.last_rejection})"
                   if info.rejected else f"no map on {topic} yet")
            return self._actions("waiting", None, stamp, reason=why)
        if pose is None:
            why = why_no_pose or "no robot pose yet"
            if self._done is not None:  # nothing to drive to anyway: a lost pose does not undo done
                return self._keep_done(stamp, f"no pose ({why})")
            return self._actions("waiting", None, stamp, reason=why)
        with self._lock:
            failed, self._failed = self._failed, []
        for goal in failed:  # here, on the engine's thread: blacklist() must not run during an update
            self.engine.blacklist(goal)
        self.activity = "the engine is updating the planning grid, frontiers and graph"
        try:
            plan = self.engine.update(grid, pose, stamp)
        except Exception:  # noqa: BLE001 - a robot's node logs and goes on; the status counts it
            self.errors += 1
            return self._actions("error", None, stamp, reason=traceback.format_exc(limit=8))
        finally:
            self.activity = "idle"
        why = ""
        if self._done is not None:
            if plan.status == "done":
                self._done = _Done(grid, self._done.reason, self._done.stamp)  # the engine agrees: this map is done
            else:
                change = map_change_m2(self._done.grid, grid)
                if change < self.params.reopen_area:
                    return self._keep_done(stamp, f"the engine says {plan.status} ({plan.reason}), but only "
                                                  f"{change:.2f} m^2 of the map is new since done "
                                                  f"(~reopen_area {self.params.reopen_area:g} m^2)")
                why = (f"the map gained {change:.2f} m^2 since done (>= ~reopen_area "
                       f"{self.params.reopen_area:g} m^2): {plan.reason}")
                self._done = None
        elif plan.status == "done":
            self._done = _Done(grid, plan.reason, stamp)
        goal, cancel = None, False
        if plan.waypoint is not None:
            if self.params.use_move_base:
                goal = self._goal_to_send(plan, pose)
        elif self.params.use_move_base and self._goal_active:
            cancel = True  # done or stuck: explore_lite stops move_base too
            self._goal_active = False
            self._goal_sent = None
        return self._actions(plan.status, plan, stamp, why=why, waypoint=plan.waypoint, goal=goal, cancel=cancel)

    def _keep_done(self, stamp: float, note: str) -> Actions:
        cancel = self.params.use_move_base and self._goal_active
        if cancel:
            self._goal_active = False
            self._goal_sent = None
        return self._actions("done", None, stamp, reason=f"{self._done.reason}; done is kept: {note}", cancel=cancel)

    def _goal_to_send(self, plan: Plan, pose: Sequence[float]) -> tuple[float, float, float] | None:
        gx, gy = plan.goal if plan.goal is not None else plan.waypoint
        yaw = math.atan2(gy - float(pose[1]), gx - float(pose[0]))
        tol = self.params.goal_tolerance
        last = self._goal_sent
        if last is not None and self._goal_active and math.hypot(gx - last[0], gy - last[1]) <= tol:
            return None
        with self._lock:
            # An abort that arrived during this cycle's engine call is blacklisted only at the
            # next cycle: until then the goal given up on must not go out again.
            if any(math.hypot(gx - fx, gy - fy) <= tol for fx, fy in self._failed):
                return None
            self._goal_sent = (float(gx), float(gy), yaw)
            self._goal_active = True
            self.goal_counts["sent"] += 1
        return self._goal_sent

    def _actions(self, state: str, plan: Plan | None, stamp: float, reason: str = "", why: str = "",
                 **kw) -> Actions:
        transition = None
        if state != self.state:
            transition = {"from": self.state, "to": state, "why": why or (plan.reason if plan is not None else reason),
                          "t": stamp}
            self.transitions.append(transition)
            self.state, self.state_since = state, stamp
        doc = self.document(state, plan, reason, kw.get("waypoint"))
        return Actions(state, json.dumps(doc), plan.reason if plan is not None else reason, plan,
                       doc=doc, transition=transition, **kw)

    def document(self, state: str, plan: Plan | None = None, reason: str = "",
                 waypoint: tuple[float, float] | None = None) -> dict:
        """The ``~status`` document for ``state`` (and ``plan``, if any), without changing anything."""
        info = self.map.info
        grid = self.map.grid()
        extra = {"state": state, "state_since": self.state_since,
                 "transition": self.transitions[-1] if self.transitions else None,
                 "transitions": len(self.transitions), "paused": self.paused, "planner": self.params.planner,
                 "cycles": self.cycles, "errors": self.errors, "stats": dict(self.engine.stats),
                 "move_base": {**self.goal_counts, "last": self.last_goal} if self.params.use_move_base else None,
                 "map": {"frame_id": info.frame_id, "maps": info.maps, "updates": info.updates,
                         "updates_dropped": info.updates_dropped,
                         "width": grid.width if grid is not None else 0,
                         "height": grid.height if grid is not None else 0,
                         "resolution": grid.resolution if grid is not None else 0.0,
                         "rejected": info.rejected, "last_rejection": info.last_rejection,
                         "rejected_last": info.rejected_last}}
        if plan is None:
            extra.update(status=state, reason=reason, waypoint=waypoint, goal=None)
        doc = json.loads(plan_status(plan, **extra))
        if info.rejected_last and grid is not None:
            doc["reason"] = (f"{doc.get('reason', '')}; the newest map on {self.params.costmap_topic} was rejected "
                             f"({info.last_rejection}): planning on the one before")
        return doc


def marker_geometry(engine: ExplorationEngine, plan: Plan | None) -> dict[str, np.ndarray]:
    """The points of the ``~frontiers`` and ``~graph`` markers, metres in the map frame:
    ``frontiers`` (M, 2), ``nodes`` (N, 2), ``edges`` (E, 2, 2) undirected segments, ``path``
    (P, 2) and ``goal`` (0 or 1, 2)."""
    nodes, edges = engine.graph_m()
    if len(edges):
        pairs = np.unique(np.sort(np.asarray(edges, dtype=np.int64), axis=1), axis=0)
        segs = nodes[pairs]
    else:
        segs = np.zeros((0, 2, 2))
    path = np.asarray(plan.path if plan is not None and plan.path else np.zeros((0, 2)), dtype=np.float64)
    goal = np.asarray([plan.goal] if plan is not None and plan.goal is not None else np.zeros((0, 2)),
                      dtype=np.float64)
    return {"frontiers": engine.frontiers_m(), "nodes": nodes, "edges": segs, "path": path.reshape(-1, 2),
            "goal": goal.reshape(-1, 2)}


class PlannerNode:
    """The ROS side: subscriptions, publications, services and the planning loop."""

    def __init__(self, rospy, params: PlannerParams) -> None:
        self.rospy = rospy
        self.params = params
        self.core = PlannerCore(params)
        geometry_msgs = import_ros_module("geometry_msgs.msg")
        nav_msgs = import_ros_module("nav_msgs.msg")
        std_msgs = import_ros_module("std_msgs.msg")
        self.msgs = {"PointStamped": geometry_msgs.PointStamped, "String": std_msgs.String,
                     "Float64": std_msgs.Float64}
        from rospy.numpy_msg import numpy_msg

        rospy.Subscriber(params.costmap_topic, numpy_msg(nav_msgs.OccupancyGrid), self._on_map, queue_size=1)
        try:
            map_msgs = import_ros_module("map_msgs.msg")
        except ImportError:
            rospy.logwarn("map_msgs is not installed (apt-get install python3-map-msgs): %s is not read",
                          params.updates_topic)
        else:
            rospy.Subscriber(params.updates_topic, numpy_msg(map_msgs.OccupancyGridUpdate), self._on_update,
                             queue_size=50)
        self._odom: tuple[float, float, float] | None = None
        self._odom_at = 0.0
        self._odom_frame = ""
        self._tf = None
        if params.pose_source == "odom":
            rospy.Subscriber(params.odom_topic, nav_msgs.Odometry, self._on_odom, queue_size=1)
        else:
            tf2_ros = import_ros_module("tf2_ros")
            self._tf = tf2_ros.Buffer()
            self._tf_listener = tf2_ros.TransformListener(self._tf)
        self.pub_waypoint = rospy.Publisher(params.waypoint_topic, geometry_msgs.PointStamped, queue_size=1)
        self.pub_status = rospy.Publisher("~status", std_msgs.String, queue_size=1, latch=True)
        self.pub_time = rospy.Publisher("~planning_time", std_msgs.Float64, queue_size=1)
        self.pub_markers = None
        if params.visualize:
            vis = import_ros_module("visualization_msgs.msg")
            self.msgs["Marker"], self.msgs["MarkerArray"] = vis.Marker, vis.MarkerArray
            self.msgs["Point"] = geometry_msgs.Point
            self.pub_markers = (rospy.Publisher("~frontiers", vis.MarkerArray, queue_size=1),
                                rospy.Publisher("~graph", vis.MarkerArray, queue_size=1))
        self._setup_pause(std_msgs)
        self.move_base = None
        if params.use_move_base:
            actionlib = import_ros_module("actionlib")
            mb = import_ros_module("move_base_msgs.msg")
            self.msgs["MoveBaseGoal"], self.msgs["PoseStamped"] = mb.MoveBaseGoal, geometry_msgs.PoseStamped
            self.move_base = actionlib.SimpleActionClient(params.move_base_action, mb.MoveBaseAction)
        self.frequency = params.planner_frequency
        self._setup_reconfigure()
        self._status_lock = threading.Lock()
        self._last_doc: dict = {}
        self._job: tuple = (None, "", 0.0)
        self._job_ready = threading.Event()
        self._idle = threading.Event()
        self._idle.set()
        self._busy_since: float | None = None

    def _setup_reconfigure(self) -> None:
        """dynamic_reconfigure for the parameters of :data:`reconfigure.RUNTIME` (a config type
        built in Python: no catkin build)."""
        try:
            server = import_ros_module("dynamic_reconfigure.server")
        except ImportError:
            self.rospy.logwarn("dynamic_reconfigure is not installed (apt-get install python3-dynamic-reconfigure): "
                               "the parameters cannot change while the node runs")
            self.reconfigure = None
            return
        self.reconfigure = server.Server(reconfigure.config_type(self.params), self._on_reconfigure)

    def _on_reconfigure(self, config, _level):
        try:
            new = reconfigure.apply(self.params, config)
        except ParamError as exc:
            self.rospy.logerr("dynamic_reconfigure: %s; the node keeps %s", exc,
                              {n: getattr(self.params, n) for n in reconfigure.RUNTIME})
            for name in reconfigure.RUNTIME:
                config[name] = getattr(self.params, name)
            return config
        changed = {n: getattr(new, n) for n in reconfigure.RUNTIME if getattr(new, n) != getattr(self.params, n)}
        if changed:
            self.set_params(new)
            self.rospy.loginfo("parameters changed at runtime: %s", changed)
        return config

    def set_params(self, params: PlannerParams) -> None:
        """Use ``params`` from the next cycle on (those of :data:`reconfigure.RUNTIME` may differ
        from the running ones; the rest are read once at start-up)."""
        self.params = self.core.params = params
        self.frequency = params.planner_frequency
        engine = self.core.engine
        engine.config = replace(engine.config, progress_timeout=params.progress_timeout or None,
                                min_frontier_size=params.min_frontier_size, blacklist_radius=params.blacklist_radius,
                                snap_radius=params.snap_radius, return_to_start=params.return_to_init)

    def _setup_pause(self, std_msgs) -> None:
        rospy = self.rospy
        try:
            std_srvs = import_ros_module("std_srvs.srv")
        except ImportError:
            std_srvs = None
        if std_srvs is not None:
            def service(fn):
                def handler(_req):
                    fn()
                    return std_srvs.EmptyResponse()
                return handler
            rospy.Service("~pause", std_srvs.Empty, service(self._pause))
            rospy.Service("~resume", std_srvs.Empty, service(self._resume))
        else:
            rospy.logwarn("std_srvs is not installed (apt-get install python3-std-srvs): ~pause / ~resume are "
                          "topics only")
            rospy.Subscriber("~pause", std_msgs.Empty, lambda _m: self._pause(), queue_size=1)
        # m-explore-ros2's topic: true resumes, false pauses.
        rospy.Subscriber("~resume", std_msgs.Bool, lambda m: self._resume() if m.data else self._pause(),
                         queue_size=1)

    def _pause(self) -> None:
        self.core.pause()
        self.rospy.loginfo("exploration paused")

    def _resume(self) -> None:
        self.core.resume()
        self.rospy.loginfo("exploration resumed")

    # ------------------------------------------------------------------ callbacks
    def _on_map(self, msg) -> None:
        try:
            self.core.map.set_map(msg)
        except ValueError as exc:  # counted by MapState: ~status shows it (map.rejected, the reason)
            self.rospy.logerr("ignoring the map on %s: %s", self.params.costmap_topic, exc)

    def _on_update(self, msg) -> None:
        try:
            if not self.core.map.apply_update(msg):
                self.rospy.logwarn_throttle(10.0, "map update before any full map on %s: dropped",
                                            self.params.costmap_topic)
        except ValueError as exc:
            self.rospy.logerr("ignoring a map update on %s: %s", self.params.updates_topic, exc)

    def _on_odom(self, msg) -> None:
        stamp = msg.header.stamp.to_sec()
        # An unstamped message (stamp 0) is as old as its arrival.
        self._odom_at = stamp if stamp > 0 else self.rospy.get_time()
        self._odom = pose2d(msg.pose.pose)
        self._odom_frame = msg.header.frame_id.lstrip("/")

    def map_frame(self) -> str:
        return self.core.map.info.frame_id.lstrip("/") or self.params.global_frame

    def _stale(self, age: float, what: str, fix: str) -> str:
        """Why a pose of this ``age`` (seconds) is not used, or "" if it is fresh enough."""
        tol = self.params.transform_tolerance
        if tol <= 0 or age <= tol:
            return ""
        return f"{what} is {age:.2f} s old (more than ~transform_tolerance {tol:g} s): {fix}"

    def pose(self) -> tuple[tuple[float, float, float] | None, str]:
        """The robot's (x, y, yaw) in the map frame, or (None, why): none yet, another frame, or
        older than ``~transform_tolerance`` (a stopped odometry or TF must stop the waypoints
        rather than let the node plan from where the robot was, as explore_lite's pose check)."""
        frame = self.map_frame()
        rospy = self.rospy
        if self._tf is None:
            if self._odom is None:
                return None, f"no odometry on {self.params.odom_topic} yet"
            if self._odom_frame and self._odom_frame != frame:
                return None, (f"odometry on {self.params.odom_topic} is in frame {self._odom_frame!r}, the map in "
                              f"{frame!r}: publish it in the map frame, or set ~pose_source tf")
            stale = self._stale(rospy.get_time() - self._odom_at, f"the odometry on {self.params.odom_topic}",
                                "is the odometry (or the state estimation) still running?")
            return (None, stale) if stale else (self._odom, "")
        try:
            t = self._tf.lookup_transform(frame, self.params.robot_base_frame, rospy.Time(0),
                                          rospy.Duration(self.params.transform_tolerance))
        except Exception as exc:  # noqa: BLE001 - tf2's lookup, connectivity and extrapolation errors
            return None, f"no transform {frame} -> {self.params.robot_base_frame}: {exc}"
        stamp = t.header.stamp.to_sec()
        # stamp 0: a chain of static transforms only, which has no age
        if stamp > 0:
            stale = self._stale(rospy.get_time() - stamp, f"the latest transform {frame} -> "
                                f"{self.params.robot_base_frame}", "is the robot's TF (odometry, SLAM) still "
                                "being published?")
            if stale:
                return None, stale
        tr, q = t.transform.translation, t.transform.rotation
        return (tr.x, tr.y, yaw_of_quaternion(q.x, q.y, q.z, q.w)), ""

    # ------------------------------------------------------------------ the loop
    def cycle(self, pose: tuple[float, float, float] | None = None, why: str = "",
              stamp: float | None = None, looked_up: bool = False) -> Actions:
        """One planning cycle: the pose (looked up here unless ``looked_up``), the engine, then
        every output. The spin loop runs it on the planning thread."""
        rospy = self.rospy
        if not looked_up:
            pose, why = self.pose()
        t0 = time.monotonic()
        act = self.core.step(pose, rospy.get_time() if stamp is None else stamp, why)
        frame = self.map_frame()
        now = rospy.Time.now()
        if act.waypoint is not None and self.params.publish_waypoint:
            msg = self.msgs["PointStamped"]()
            msg.header.stamp, msg.header.frame_id = now, frame
            msg.point.x, msg.point.y = act.waypoint
            self.pub_waypoint.publish(msg)
        if self.move_base is not None:
            if act.cancel:
                self.move_base.cancel_all_goals()
            if act.goal is not None:
                self._send_goal(act.goal, frame, now)
        took = time.monotonic() - t0
        act.doc["planning"] = {"busy": False, "activity": "idle", "last_cycle_s": round(took, 4),
                               "budget_s": self.params.planning_budget}
        act.status = json.dumps(act.doc)
        with self._status_lock:
            self._last_doc = act.doc
        self.pub_status.publish(self.msgs["String"](data=act.status))
        if act.plan is not None:
            self.pub_time.publish(self.msgs["Float64"](data=act.plan.total_s))
            if self.pub_markers is not None:
                self._publish_markers(act.plan, frame, now)
        if act.state == "error":
            rospy.logerr_throttle(10.0, "the engine raised (%d so far); the node goes on: %s", self.core.errors,
                                  act.reason)
        if act.transition is not None:
            tr = act.transition
            rospy.loginfo("state %s -> %s: %s", tr["from"], tr["to"], tr["why"])
        return act

    def _send_goal(self, goal: tuple[float, float, float], frame: str, now) -> None:
        if not self.move_base.wait_for_server(self.rospy.Duration(0.05)):
            self.rospy.logwarn_throttle(10.0, "no move_base action server on %s: the goal waits",
                                        self.params.move_base_action)
            self.core.goal_finished("no_server")  # not a failure of the goal: send it again next cycle
            return
        g = self.msgs["MoveBaseGoal"]()
        g.target_pose.header.frame_id, g.target_pose.header.stamp = frame, now
        p = g.target_pose.pose
        p.position.x, p.position.y = goal[0], goal[1]
        p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = quaternion_of_yaw(goal[2])
        def done(state: int, _result) -> None:
            outcome = GOAL_OUTCOMES.get(int(state), f"state {int(state)}")
            text = self.move_base.get_goal_status_text() if outcome in FAILED_OUTCOMES else ""
            if outcome in FAILED_OUTCOMES:
                self.rospy.logwarn("move_base %s the goal (%.2f, %.2f)%s: blacklisted", outcome, goal[0], goal[1],
                                   f" ({text})" if text else "")
            self.core.goal_finished(outcome, goal[:2], text)

        self.move_base.send_goal(g, done_cb=done)

    def _publish_markers(self, plan: Plan, frame: str, now) -> None:
        geo = marker_geometry(self.core.engine, plan)
        Marker, Point = self.msgs["Marker"], self.msgs["Point"]

        def marker(ns: str, kind: int, pts: np.ndarray, rgba, scale: float) -> object:
            m = Marker()
            m.header.frame_id, m.header.stamp = frame, now
            m.ns, m.id, m.type, m.action = ns, 0, kind, Marker.ADD
            m.pose.orientation.w = 1.0
            m.scale.x = m.scale.y = m.scale.z = scale
            m.color.r, m.color.g, m.color.b, m.color.a = rgba
            m.points = [Point(x=float(x), y=float(y), z=0.0) for x, y in pts.reshape(-1, 2)]
            return m

        frontiers = self.msgs["MarkerArray"](markers=[
            marker("frontiers", Marker.POINTS, geo["frontiers"], (1.0, 0.2, 0.2, 1.0), 0.15)])
        graph = self.msgs["MarkerArray"](markers=[
            marker("nodes", Marker.POINTS, geo["nodes"], (0.2, 0.4, 1.0, 1.0), 0.12),
            marker("edges", Marker.LINE_LIST, geo["edges"], (0.6, 0.6, 0.6, 0.5), 0.02),
            marker("path", Marker.LINE_STRIP, geo["path"], (0.1, 0.8, 0.1, 1.0), 0.05),
            marker("goal", Marker.SPHERE_LIST, geo["goal"], (1.0, 0.8, 0.0, 1.0), 0.3)])
        self.pub_markers[0].publish(frontiers)
        self.pub_markers[1].publish(graph)

    def _plan_loop(self) -> None:
        """The planning thread: one cycle per job the spin loop hands over."""
        rospy = self.rospy
        while not rospy.is_shutdown():
            if not self._job_ready.wait(0.5):
                continue
            self._job_ready.clear()
            pose, why, stamp = self._job
            self._busy_since = time.monotonic()
            try:
                self.cycle(pose, why, stamp, looked_up=True)
            except Exception:  # noqa: BLE001 - a failed publish must not end the planning thread
                rospy.logerr("planning cycle failed: %s", traceback.format_exc(limit=8))
            finally:
                took = time.monotonic() - self._busy_since
                self._busy_since = None
                self._idle.set()
            if took > self.params.planning_budget:
                rospy.logwarn("planning cycle %d took %.1f s (~planning_budget %g s)", self.core.cycles, took,
                              self.params.planning_budget)

    def busy_status(self, busy_s: float) -> str:
        """The last ``~status`` with what the running cycle does and for how long (``planning``)."""
        with self._status_lock:
            doc = dict(self._last_doc)
        if not doc:
            doc = self.core.document(self.core.state, reason="the first planning cycle is running")
        budget = self.params.planning_budget
        doc["planning"] = {"busy": True, "activity": self.core.activity, "busy_s": round(busy_s, 3),
                           "cycle": self.core.cycles, "budget_s": budget, "over_budget": busy_s > budget}
        return json.dumps(doc)

    def spin(self) -> None:
        """The node's loop at ``~planner_frequency``: hand a cycle (with the pose looked up here)
        to the planning thread when it is free; while it is busy, publish ``~status`` with what
        it is doing and warn once it runs past ``~planning_budget``. So a slow engine call (a
        large map, the first call of a learned planner) never silences the status."""
        rospy = self.rospy
        worker = threading.Thread(target=self._plan_loop, name="planning", daemon=True)
        worker.start()
        frequency = self.frequency
        rate = rospy.Rate(frequency)
        warned: tuple = ((), 0.0)  # (cycle, activity) last warned about, when
        while not rospy.is_shutdown():
            since = self._busy_since
            if self._idle.is_set():
                pose, why = self.pose()
                self._job = (pose, why, rospy.get_time())
                self._idle.clear()
                self._job_ready.set()
            elif since is not None:
                busy = time.monotonic() - since
                self.pub_status.publish(self.msgs["String"](data=self.busy_status(busy)))
                key = (self.core.cycles, self.core.activity)
                if busy > self.params.planning_budget and (key != warned[0] or time.monotonic() - warned[1] >= 5.0):
                    # every 5 s, and at once when the cycle moves on (grid and graph -> decision)
                    warned = (key, time.monotonic())
                    rospy.logwarn("planning cycle %d has run %.1f s (~planning_budget %g s), the robot gets no new "
                                  "waypoint until it ends; now: %s", key[0], busy, self.params.planning_budget, key[1])
            if self.frequency != frequency:
                frequency = self.frequency
                rate = rospy.Rate(frequency)
            try:
                rate.sleep()
            except rospy.ROSInterruptException:
                break


def main(argv: Sequence[str] | None = None) -> int:
    """``deepexplore-ros-planner`` / ``python -m deepexplore.ros.planner_node``."""
    return run_node("explore", PlannerParams, PlannerNode, argv,
                    doc="deepexplore planner node: /map (+ /map_updates) and the pose in, /way_point or move_base "
                        "goals out (docs/robot.md)")


if __name__ == "__main__":
    sys.exit(main())
