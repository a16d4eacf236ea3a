<?xml version="1.0"?>
<!-- Lets roslaunch find the tempjax nodes: put this folder on ROS_PACKAGE_PATH. -->
<package format="2">
  <name>tempjax</name>
  <version>0.1.0</version>
  <description>Temporally local maps for teach-and-repeat navigation: the temporal map
    preprocessor (a drop-in for stroll_bearnav's) and a standalone navigator.</description>
  <maintainer email="tempjax@localhost">tempjax</maintainer>
  <license>MIT</license>
  <buildtool_depend>catkin</buildtool_depend>
  <exec_depend>rospy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
</package>
