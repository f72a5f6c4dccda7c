<?xml version="1.0"?>
<package format="2">
  <name>deep_ibvs</name>
  <version>0.1.0</version>
  <description>
    Image-based visual servoing of a Parrot Bebop 2 to a desired view of a
    planar target, with the target's corners found by a CNN (Rust, rosrust).
  </description>
  <maintainer email="deep-ibvs@example.org">deep_ibvs developers</maintainer>
  <license>MIT</license>
  <license>Apache-2.0</license>

  <!-- Built with cargo (see README), not catkin. -->
  <buildtool_depend>cargo</buildtool_depend>

  <exec_depend>rosbag</exec_depend>
  <exec_depend>roslaunch</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>

  <export>
  </export>
</package>
