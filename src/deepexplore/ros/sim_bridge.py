"""The simulator bridge: the project's simulator as a fake robot on ROS 1.

``python -m deepexplore.ros.sim_bridge [_map:=SPEC] [_param:=value ...]`` (or
``deepexplore-ros-sim``) loads a map (``office:SEED:...``, ``generated:...``, a ROS YAML; see
``deepexplore.maps.load_map``), puts a :class:`~deepexplore.ros.simdrive.DrivingRobot` on it and

- publishes its belief as ``nav_msgs/OccupancyGrid`` on ``/map`` (latched, ``~resolution``:
  0.05 m or the map's cell / N nearest to it; whole, or with ``~grow`` cropped to the known part so that it grows, with
  ``~flip_fraction`` SLAM noise), and with ``~publish_updates`` the changed box in between
  as ``map_msgs/OccupancyGridUpdate`` on ``/map_updates``;
- publishes TF ``map -> odom`` (static, identity) and ``odom -> base_link``, and
  ``nav_msgs/Odometry`` on ``/state_estimation`` (frame ``map``);
- drives to each ``geometry_msgs/PointStamped`` on ``/way_point`` at ``~speed`` (default: the
  profile's, 2 m/s) over known free cells, scanning as it goes; a waypoint in a wall, outside
  the map or with no known free route is refused (the robot stops, the bridge logs why);
- with ``~move_base_server``, also serves the ``move_base`` action (MoveBaseAction): a goal
  succeeds on arrival and is aborted when refused;
- publishes ``~status`` (std_msgs/String, JSON): the explored share of what a disc of
  ``~robot_radius`` can cover (the ground truth the planner never sees), distance, pose, state,
  refusals.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections.abc import Sequence

import numpy as np

from deepexplore.ros import import_ros_module
from deepexplore.ros.convert import changed_box, quaternion_of_yaw
from deepexplore.ros.node import run_node
from deepexplore.ros.params import BridgeParams
from deepexplore.ros.simdrive import DEFAULT_PUBLISHED_CELL, DrivingRobot, bridge_robot


class SimBridge:
    """The bridge node; all motion and sensing is :class:`DrivingRobot`'s."""

    def __init__(self, rospy, params: BridgeParams, robot: DrivingRobot | None = None) -> None:
        self.rospy = rospy
        self.params = params
        self.robot = robot if robot is not None else bridge_robot(params)
        self.lock = threading.Lock()
        self.waypoints = 0
        self.goals = 0
        self._last_map: np.ndarray | None = None
        self._last_frame: tuple | None = None
        self._last_full = -math.inf
        geometry_msgs = import_ros_module("geometry_msgs.msg")
        nav_msgs = import_ros_module("nav_msgs.msg")
        std_msgs = import_ros_module("std_msgs.msg")
        tf2_ros = import_ros_module("tf2_ros")
        self.m = {"OccupancyGrid": nav_msgs.OccupancyGrid, "Odometry": nav_msgs.Odometry,
                  "TransformStamped": geometry_msgs.TransformStamped, "String": std_msgs.String}
        self.pub_map = rospy.Publisher(params.map_topic, nav_msgs.OccupancyGrid, queue_size=1, latch=True)
        self.pub_update = None
        if params.publish_updates:
            map_msgs = import_ros_module("map_msgs.msg")
            self.m["OccupancyGridUpdate"] = map_msgs.OccupancyGridUpdate
            bridge = self

            class _NewSubscriber(rospy.SubscribeListener):
                def peer_subscribe(self, topic_name, topic_publish, peer_publish):
                    # A late subscriber has only the latched full map, which the patches since do
                    # not bring up to date: send a full map next (costmap_2d does the same).
                    bridge._last_full = -math.inf

            self.pub_update = rospy.Publisher(params.map_topic + "_updates", map_msgs.OccupancyGridUpdate,
                                              queue_size=10, subscriber_listener=_NewSubscriber())
        self.pub_odom = rospy.Publisher(params.odom_topic, nav_msgs.Odometry, queue_size=5)
        self.pub_status = rospy.Publisher("~status", std_msgs.String, queue_size=1, latch=True)
        self.tf = tf2_ros.TransformBroadcaster()
        self.static_tf = tf2_ros.StaticTransformBroadcaster()
        rospy.Subscriber(params.waypoint_topic, geometry_msgs.PointStamped, self._on_waypoint, queue_size=5)
        self.action = None
        self._goal_handle_active = False
        if params.move_base_server:
            actionlib = import_ros_module("actionlib")
            mb = import_ros_module("move_base_msgs.msg")
            self.m["MoveBaseResult"] = mb.MoveBaseResult
            self.action = actionlib.SimpleActionServer("move_base", mb.MoveBaseAction, auto_start=False)
            self.action.register_goal_callback(self._on_goal)
            self.action.register_preempt_callback(self._on_preempt)
            self.action.start()

    # ------------------------------------------------------------------ commands
    def _frame_ok(self, frame_id: str, what: str) -> bool:
        frame = frame_id.lstrip("/")
        if frame and frame != self.params.global_frame:
            self.rospy.logwarn("refusing the %s in frame %r: the bridge takes %s only", what, frame,
                               self.params.global_frame)
            return False
        return True

    def _drive(self, xy: tuple[float, float], what: str) -> str:
        with self.lock:
            reason = self.robot.drive_to(xy)
        if reason:
            self.rospy.logwarn_throttle(2.0, "%s refused, stopping: %s", what, reason)
        return reason

    def _on_waypoint(self, msg) -> None:
        self.waypoints += 1
        if self._frame_ok(msg.header.frame_id, "waypoint"):
            self._drive((msg.point.x, msg.point.y), "waypoint")

    def _on_goal(self) -> None:
        goal = self.action.accept_new_goal()
        self.goals += 1
        pose = goal.target_pose
        if not self._frame_ok(pose.header.frame_id, "move_base goal"):
            self.action.set_aborted(self.m["MoveBaseResult"](), f"goal frame must be {self.params.global_frame}")
            return
        with self.lock:
            self.robot.target = None  # a new goal always re-routes
        reason = self._drive((pose.pose.position.x, pose.pose.position.y), "move_base goal")
        if reason:
            self.action.set_aborted(self.m["MoveBaseResult"](), reason)
        else:
            self._goal_handle_active = True

    def _on_preempt(self) -> None:
        with self.lock:
            self.robot.stop()
        self._goal_handle_active = False
        self.action.set_preempted()

    # ------------------------------------------------------------------ publishing
    def _transform(self, parent: str, child: str, xy: tuple[float, float], yaw: float, stamp):
        t = self.m["TransformStamped"]()
        t.header.stamp, t.header.frame_id, t.child_frame_id = stamp, parent, child
        t.transform.translation.x, t.transform.translation.y = xy
        q = quaternion_of_yaw(yaw)
        r = t.transform.rotation
        r.x, r.y, r.z, r.w = q
        return t

    def publish_pose(self, stamp) -> None:
        p = self.params
        with self.lock:
            xy, yaw = self.robot.pose, self.robot.yaw
            moving = self.robot.state == "driving"
        self.tf.sendTransform(self._transform(p.odom_frame, p.robot_base_frame, xy, yaw, stamp))
        odom = self.m["Odometry"]()
        odom.header.stamp, odom.header.frame_id, odom.child_frame_id = stamp, p.global_frame, p.robot_base_frame
        odom.pose.pose.position.x, odom.pose.pose.position.y = xy
        o = odom.pose.pose.orientation
        o.x, o.y, o.z, o.w = quaternion_of_yaw(yaw)
        if moving:
            odom.twist.twist.linear.x = self.robot.speed_mps
        self.pub_odom.publish(odom)

    def publish_map(self, stamp, wall: float) -> None:
        p = self.params
        with self.lock:
            grid = self.robot.published_grid(p.grow, p.chunk, p.flip_fraction)
        frame = (grid.width, grid.height, grid.origin[:2])
        if self.pub_update is not None and frame == self._last_frame and wall - self._last_full < p.full_map_period:
            box = changed_box(self._last_map, grid.data)
            if box is not None:
                x, y, w, h = box
                u = self.m["OccupancyGridUpdate"]()
                u.header.stamp, u.header.frame_id = stamp, p.global_frame
                u.x, u.y, u.width, u.height = x, y, w, h
                u.data = grid.data[y:y + h, x:x + w].ravel().tolist()
                self.pub_update.publish(u)
        else:
            msg = self.m["OccupancyGrid"]()
            msg.header.stamp, msg.header.frame_id = stamp, p.global_frame
            info = msg.info
            info.map_load_time = stamp
            info.resolution, info.width, info.height = grid.resolution, grid.width, grid.height
            info.origin.position.x, info.origin.position.y = grid.origin[0], grid.origin[1]
            info.origin.orientation.w = 1.0
            msg.data = grid.data.ravel().tolist()
            self.pub_map.publish(msg)
            self._last_full = wall
        self._last_map, self._last_frame = grid.data, frame

    def status(self) -> dict:
        r = self.robot
        with self.lock:
            return {"explored": r.explored, "distance_m": r.distance_m, "pose": list(r.pose), "yaw": r.yaw,
                    "state": r.state, "target": None if r.target is None else list(r.target),
                    "refusals": r.refusals, "last_refusal": r.last_refusal, "waypoints": self.waypoints,
                    "goals": self.goals, "scans": r.scans, "cell_size_m": r.resolution, "map": self.params.map}

    # ------------------------------------------------------------------ the loop
    def spin(self) -> None:
        rospy, p = self.rospy, self.params
        self.static_tf.sendTransform(self._transform(p.global_frame, p.odom_frame, (0.0, 0.0), 0.0,
                                                     rospy.Time.now()))
        rate = rospy.Rate(p.rate)
        last = time.monotonic()
        next_map = 0.0
        rospy.loginfo("sim bridge: %s at %g m, robot at (%.2f, %.2f), %g m/s", p.map, self.robot.resolution,
                      *self.robot.pose, self.robot.speed_mps)
        if p.resolution <= 0 and abs(self.robot.resolution - DEFAULT_PUBLISHED_CELL) > 1e-9:
            rospy.loginfo("publishing the map at %g m: the whole fraction of the map's cell nearest to %g m, which "
                          "does not divide it (~resolution 0)", self.robot.resolution, DEFAULT_PUBLISHED_CELL)
        while not rospy.is_shutdown():
            wall = time.monotonic()
            dt, last = min(wall - last, 0.25), wall  # a stall (CPU contention) is not a teleport
            with self.lock:
                was = self.robot.state
                self.robot.advance(dt)
                arrived = was == "driving" and self.robot.state == "arrived"
            if arrived and self.action is not None and self._goal_handle_active:
                self._goal_handle_active = False
                self.action.set_succeeded(self.m["MoveBaseResult"]())
            stamp = rospy.Time.now()
            self.publish_pose(stamp)
            if wall >= next_map:
                next_map = wall + 1.0 / p.map_rate
                self.publish_map(stamp, wall)
                self.pub_status.publish(self.m["String"](data=json.dumps(self.status())))
            try:
                rate.sleep()
            except rospy.ROSInterruptException:
                break


def main(argv: Sequence[str] | None = None) -> int:
    """``deepexplore-ros-sim`` / ``python -m deepexplore.ros.sim_bridge``."""
    return run_node("sim_bridge", BridgeParams, SimBridge, argv,
                    doc="deepexplore simulator bridge: a simulated robot and its SLAM map on ROS (docs/robot.md)")


if __name__ == "__main__":
    sys.exit(main())
