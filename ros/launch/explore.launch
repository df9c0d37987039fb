<?xml version="1.0"?>
<!-- deepexplore's planner node (deepexplore.ros.planner_node): the SLAM map on /map and the
     pose from TF (or /state_estimation) in; /way_point, move_base goals, ~status, ~planning_time,
     ~frontiers and ~graph out. Every parameter is in docs/robot.md ("Parameters of the node");
     those of deepexplore.ros.reconfigure.RUNTIME also change at runtime:
       rosrun dynamic_reconfigure dynparam set /explore planner_frequency 2.0

     Beside gmapping / slam_toolbox / cartographer + move_base:
       roslaunch deepexplore_ros explore.launch use_move_base:=true
     Beside a TARE / ARiADNE-style waypoint follower (odometry on /state_estimation):
       roslaunch deepexplore_ros explore.launch pose_source:=odom
-->
<launch>
  <arg name="node_name" default="explore"/>          <!-- topics are /<node_name>/status etc. -->
  <arg name="planner" default="nearest"/>            <!-- nearest | utility | hierarchical | drl -->
  <arg name="profile" default="large"/>              <!-- large: metric, lengths in m -->
  <arg name="robot_radius" default="0.2"/>           <!-- m -->
  <arg name="planning_cell" default="0.0"/>          <!-- m; 0 = from the map and robot_radius -->
  <arg name="planner_frequency" default="1.0"/>      <!-- Hz -->
  <arg name="progress_timeout" default="30.0"/>      <!-- s; 0 = never blacklist -->
  <arg name="min_frontier_size" default="0.0"/>      <!-- m -->
  <arg name="return_to_init" default="false"/>
  <arg name="visualize" default="true"/>             <!-- ~frontiers, ~graph MarkerArrays -->
  <arg name="map_topic" default="/map"/>             <!-- nav_msgs/OccupancyGrid (+ <map_topic>_updates) -->
  <arg name="global_frame" default="map"/>           <!-- used when the map's header has no frame -->
  <arg name="robot_base_frame" default="base_link"/>
  <arg name="pose_source" default="tf"/>             <!-- tf | odom -->
  <arg name="odom_topic" default="/state_estimation"/>
  <arg name="waypoint_topic" default="/way_point"/>
  <arg name="publish_waypoint" default="true"/>
  <arg name="use_move_base" default="false"/>
  <arg name="move_base_action" default="move_base"/>
  <arg name="start_paused" default="false"/>
  <arg name="transform_tolerance" default="0.3"/>    <!-- s: the wait for the pose, and its oldest age -->
  <arg name="goal_tolerance" default="0.4"/>         <!-- m: a goal this close to the last one is not re-sent -->
  <arg name="free_thresh" default="0.196"/>          <!-- map values <= 100 * this are free (map_server's) -->
  <arg name="occupied_thresh" default="0.65"/>       <!-- map values >= 100 * this are occupied -->
  <arg name="map_updates_topic" default=""/>         <!-- map_msgs/OccupancyGridUpdate; "" = <map_topic>_updates -->
  <arg name="snap_radius" default="1.0"/>            <!-- m -->
  <arg name="blacklist_radius" default="1.0"/>       <!-- m -->
  <arg name="reopen_area" default="1.0"/>            <!-- m^2 of new map that reopens a done exploration -->
  <arg name="planning_budget" default="2.0"/>        <!-- s: a longer cycle is warned about -->
  <arg name="map_type" default="occupancy"/>         <!-- occupancy (SLAM map) | costmap (costmap_2d values) -->
  <arg name="costmap_lethal" default="99"/>          <!-- with map_type costmap: the lowest blocking cost -->
  <arg name="output" default="screen"/>

  <node pkg="deepexplore_ros" type="planner_node" name="$(arg node_name)" output="$(arg output)" required="false">
    <param name="planner" value="$(arg planner)"/>
    <param name="profile" value="$(arg profile)"/>
    <param name="robot_radius" value="$(arg robot_radius)"/>
    <param name="planning_cell" value="$(arg planning_cell)"/>
    <param name="planner_frequency" value="$(arg planner_frequency)"/>
    <param name="progress_timeout" value="$(arg progress_timeout)"/>
    <param name="min_frontier_size" value="$(arg min_frontier_size)"/>
    <param name="return_to_init" value="$(arg return_to_init)"/>
    <param name="visualize" value="$(arg visualize)"/>
    <param name="costmap_topic" value="$(arg map_topic)"/>
    <param name="global_frame" value="$(arg global_frame)"/>
    <param name="robot_base_frame" value="$(arg robot_base_frame)"/>
    <param name="pose_source" value="$(arg pose_source)"/>
    <param name="odom_topic" value="$(arg odom_topic)"/>
    <param name="waypoint_topic" value="$(arg waypoint_topic)"/>
    <param name="publish_waypoint" value="$(arg publish_waypoint)"/>
    <param name="use_move_base" value="$(arg use_move_base)"/>
    <param name="move_base_action" value="$(arg move_base_action)"/>
    <param name="start_paused" value="$(arg start_paused)"/>
    <param name="transform_tolerance" value="$(arg transform_tolerance)"/>
    <param name="goal_tolerance" value="$(arg goal_tolerance)"/>
    <param name="free_thresh" value="$(arg free_thresh)"/>
    <param name="occupied_thresh" value="$(arg occupied_thresh)"/>
    <param name="costmap_updates_topic" value="$(arg map_updates_topic)"/>
    <param name="snap_radius" value="$(arg snap_radius)"/>
    <param name="blacklist_radius" value="$(arg blacklist_radius)"/>
    <param name="reopen_area" value="$(arg reopen_area)"/>
    <param name="planning_budget" value="$(arg planning_budget)"/>
    <param name="map_type" value="$(arg map_type)"/>
    <param name="costmap_lethal" value="$(arg costmap_lethal)"/>
  </node>
</launch>
