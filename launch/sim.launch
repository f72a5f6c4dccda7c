<!-- The simulated experiment: plant_node (standing in for Gazebo) and
     ibvs_node on the bebop_autonomy topic names, with optional rviz and an
     optional rosbag record. -->
<launch>
  <arg name="world" default="ideal" doc="ideal, occlusion, illumination, markers, clutter or background"/>
  <arg name="gain" default="constant" doc="constant (the paper's lambda = 0.1) or adaptive"/>
  <arg name="convention" default="velocity" doc="cmd_vel convention: velocity or bebop"/>
  <arg name="detector" default="cnn" doc="cnn or classical"/>
  <arg name="real_time_factor" default="1.0"/>
  <arg name="sim_time" default="false" doc="publish /clock and stamp with simulated time"/>
  <arg name="rviz" default="false"/>
  <arg name="record" default="false"/>
  <arg name="bag" default="/tmp/deep_ibvs_sim.bag"/>
  <arg name="start_landed" default="false" doc="start on the floor; cmd_vel is ignored until `rostopic pub -1 /bebop/takeoff std_msgs/Empty` (bebop/land lands)"/>
  <!-- Found through the package path, so that the devel and the install
       space (catkin_make install) each use their own copy. -->
  <arg name="model" default="$(find deep_ibvs)/models/corners.onnx"/>
  <arg name="template" default="$(find deep_ibvs)/models/target_print.png"/>

  <param name="/use_sim_time" value="$(arg sim_time)"/>

  <node pkg="deep_ibvs" type="plant_node" name="plant_node" output="screen" required="true">
    <param name="world" value="$(arg world)"/>
    <param name="convention" value="$(arg convention)"/>
    <param name="real_time_factor" value="$(arg real_time_factor)"/>
    <param name="start_landed" value="$(arg start_landed)"/>
  </node>

  <node pkg="deep_ibvs" type="ibvs_node" name="ibvs_node" output="screen">
    <rosparam command="load" file="$(find deep_ibvs)/config/ibvs.yaml"/>
    <param name="gain" value="$(arg gain)"/>
    <param name="convention" value="$(arg convention)"/>
    <param name="detector" value="$(arg detector)"/>
    <param name="model" value="$(arg model)"/>
    <param name="template" value="$(arg template)"/>
    <param name="use_odom" value="true"/>
  </node>

  <node if="$(arg rviz)" pkg="rviz" type="rviz" name="rviz" args="-d $(find deep_ibvs)/launch/deep_ibvs.rviz"/>

  <node if="$(arg record)" pkg="rosbag" type="record" name="record"
        args="-O $(arg bag) --lz4 /bebop/cmd_vel /bebop/odom /ibvs_node/state /tf /plant_node/target"/>
</launch>
