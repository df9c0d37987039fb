<?xml version="1.0"?>
<!-- A source-only ROS 1 package: roslaunch finds the launch files and the node scripts here when
     this directory is on ROS_PACKAGE_PATH (docs/robot.md, "Run it"). Nothing to build. -->
<package format="2">
  <name>deepexplore_ros</name>
  <version>0.1.0</version>
  <description>deepexplore's exploration planner node and simulator bridge (the Python package deepexplore.ros)</description>
  <maintainer email="deepexplore@example.invalid">deepexplore</maintainer>
  <license>MIT</license>
  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>rospy</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>map_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>actionlib</exec_depend>
  <exec_depend>move_base_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
</package>
