<?xml version="1.0"?>
<!-- A closed loop without a robot: the simulator bridge (a simulated robot and its SLAM map)
     and the planner node.  roslaunch deepexplore_ros sim.launch [map:=office:3] [speed:=4]
     Watch: rostopic echo /sim_bridge/status (explored share), /explore/status (the plan), or add
     rviz:=true. Record it for bag.launch: rosbag record -O run.bag /map /map_updates /tf /tf_static /state_estimation -->
<launch>
  <arg name="map" default="office:2:width_m=24,height_m=16,corridors_x=2,corridors_y=1"/>
  <arg name="start" default=""/>                     <!-- "X,Y" metres; "" = the map's start -->
  <arg name="resolution" default="0.0"/>             <!-- m per published cell; 0 = the map's cell / N nearest 0.05 -->
  <arg name="profile" default="large"/>              <!-- the bridge's speed / range defaults and the planning grid -->
  <arg name="robot_radius" default="0.2"/>           <!-- m: the planner's disc, and the bridge's explored share -->
  <arg name="speed" default="2.0"/>                  <!-- m/s -->
  <arg name="sensor_range" default="0.0"/>           <!-- m; 0 = the profile's (20 m) -->
  <arg name="grow" default="true"/>                  <!-- publish only the known part: the map grows -->
  <arg name="flip_fraction" default="0.0"/>         <!-- SLAM noise: share of known cells flipped per map -->
  <arg name="publish_updates" default="false"/>      <!-- /map_updates between full maps -->
  <arg name="planner" default="nearest"/>
  <arg name="planner_frequency" default="1.0"/>
  <arg name="progress_timeout" default="30.0"/>
  <arg name="pose_source" default="tf"/>
  <arg name="use_move_base" default="false"/>        <!-- the bridge serves move_base then -->
  <arg name="visualize" default="true"/>
  <arg name="transform_tolerance" default="0.3"/>
  <arg name="goal_tolerance" default="0.4"/>
  <arg name="output" default="screen"/>
  <arg name="rviz" default="false"/>                 <!-- open RViz on ros/rviz/explore.rviz (apt-get install rviz) -->

  <node pkg="deepexplore_ros" type="sim_bridge" name="sim_bridge" output="$(arg output)">
    <param name="map" value="$(arg map)"/>
    <param name="start" value="$(arg start)"/>
    <param name="resolution" value="$(arg resolution)"/>
    <param name="profile" value="$(arg profile)"/>
    <param name="robot_radius" value="$(arg robot_radius)"/>
    <param name="speed" value="$(arg speed)"/>
    <param name="sensor_range" value="$(arg sensor_range)"/>
    <param name="grow" value="$(arg grow)"/>
    <param name="flip_fraction" value="$(arg flip_fraction)"/>
    <param name="publish_updates" value="$(arg publish_updates)"/>
    <param name="move_base_server" value="$(arg use_move_base)"/>
  </node>

  <include file="$(dirname)/explore.launch">
    <arg name="planner" value="$(arg planner)"/>
    <arg name="profile" value="$(arg profile)"/>
    <arg name="robot_radius" value="$(arg robot_radius)"/>
    <arg name="transform_tolerance" value="$(arg transform_tolerance)"/>
    <arg name="goal_tolerance" value="$(arg goal_tolerance)"/>
    <arg name="planner_frequency" value="$(arg planner_frequency)"/>
    <arg name="progress_timeout" value="$(arg progress_timeout)"/>
    <arg name="pose_source" value="$(arg pose_source)"/>
    <arg name="use_move_base" value="$(arg use_move_base)"/>
    <arg name="publish_waypoint" value="$(eval not use_move_base)"/>
    <arg name="visualize" value="$(arg visualize)"/>
    <arg name="output" value="$(arg output)"/>
  </include>

  <node if="$(arg rviz)" pkg="rviz" type="rviz" name="rviz" args="-d $(find deepexplore_ros)/rviz/explore.rviz"/>
</launch>
