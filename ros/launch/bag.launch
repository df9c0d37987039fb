<?xml version="1.0"?>
<!-- The planner node on a recorded SLAM stream: rosbag play (with its clock) feeds the map, its
     updates, TF and odometry of a bag into the planner node, which plans on them as it would
     live (its waypoints are not driven: the robot in the bag has already moved).

       roslaunch deepexplore_ros bag.launch bag:=$PWD/run.bag [planner:=drl] [rviz:=true]

     A bag of your own robot: record at least the map and TF while SLAM runs,
       rosbag record -O run.bag /map /map_updates /tf /tf_static
     (map_topic:=... if your SLAM publishes elsewhere; pose_source:=odom with odometry in the map
     frame, and add its topic to "topics"). The bag's own /way_point and move_base topics are not
     played. The player keeps the last map latched once the bag ends (its clock then stops, and
     with it the planner's cycles). -->
<launch>
  <arg name="bag"/>                                   <!-- the bag file (an absolute path) -->
  <arg name="rate" default="1.0"/>                    <!-- playback speed -->
  <arg name="start" default="0.0"/>                   <!-- s into the bag -->
  <!-- what is played: add /state_estimation (or your odometry) with pose_source:=odom. Playback
       starts once each of these topics in the bag has a subscriber (the planner node is up) -->
  <arg name="topics" default="/map /map_updates /tf /tf_static"/>
  <arg name="planner" default="nearest"/>
  <arg name="planner_frequency" default="1.0"/>
  <arg name="map_topic" default="/map"/>
  <arg name="pose_source" default="tf"/>
  <arg name="robot_base_frame" default="base_link"/>
  <arg name="robot_radius" default="0.2"/>
  <arg name="rviz" default="false"/>
  <arg name="output" default="screen"/>

  <!-- the bag's clock drives every node, so TF and map stamps are as recorded -->
  <param name="use_sim_time" value="true"/>

  <node pkg="rosbag" type="play" name="player" output="$(arg output)"
        args="--clock --wait-for-subscribers --keep-alive -r $(arg rate) -s $(arg start) $(arg bag) --topics $(arg topics)"/>

  <include file="$(dirname)/explore.launch">
    <arg name="planner" value="$(arg planner)"/>
    <arg name="planner_frequency" value="$(arg planner_frequency)"/>
    <arg name="map_topic" value="$(arg map_topic)"/>
    <arg name="pose_source" value="$(arg pose_source)"/>
    <arg name="robot_base_frame" value="$(arg robot_base_frame)"/>
    <arg name="robot_radius" value="$(arg robot_radius)"/>
    <arg name="waypoint_topic" value="/explore/way_point"/>   <!-- not the bag's robot's /way_point -->
    <arg name="visualize" value="true"/>
    <arg name="output" value="$(arg output)"/>
  </include>

  <node if="$(arg rviz)" pkg="rviz" type="rviz" name="rviz" args="-d $(find deepexplore_ros)/rviz/explore.rviz"/>
</launch>
