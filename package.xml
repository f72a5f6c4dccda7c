<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>deep_ibvs</name>
  <version>0.1.0</version>
  <description>
    Image-based visual servoing of a Parrot Bebop 2 to a desired view of a
    planar target, with the target's corners found by a CNN (Rust, rosrust).
  </description>
  <maintainer email="deep-ibvs@example.org">deep_ibvs developers</maintainer>
  <license>MIT</license>
  <license>Apache-2.0</license>

  <!-- catkin calls cargo (CMakeLists.txt, cmake/cargo.cmake); outside a
       workspace `make build` runs the same cargo build. -->
  <buildtool_depend>catkin</buildtool_depend>
  <buildtool_depend>cargo</buildtool_depend>

  <!-- deep_ibvs/ServoState for Python and C++ (genpy, gencpp). -->
  <build_depend>message_generation</build_depend>
  <exec_depend>message_runtime</exec_depend>
  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>

  <!-- The Rust build itself: OpenCV 4 and clang/libclang for the opencv
       crate's binding generator (rosdep keys). -->
  <build_depend>libopencv-dev</build_depend>
  <build_depend>libclang-dev</build_depend>
  <build_depend>clang</build_depend>
  <build_depend>pkg-config</build_depend>
  <exec_depend>libopencv-dev</exec_depend>

  <!-- The nodes speak these messages (rosrust types from the vendored
       definitions in msg/); rostopic, rviz and rosbag need their Python
       and C++ sides. -->
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>

  <!-- The launch files: roslaunch, rosbag record, and rviz (rviz:=true). -->
  <exec_depend>roslaunch</exec_depend>
  <exec_depend>rosbag</exec_depend>
  <exec_depend>rviz</exec_depend>

  <export>
  </export>
</package>
