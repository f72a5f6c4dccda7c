<!-- The servo alone, for a real Parrot Bebop 2 driven by bebop_autonomy
     (bebop_driver publishes /bebop/image_raw, /bebop/camera_info and
     /bebop/odom, and takes /bebop/cmd_vel in its [-1, 1] convention).

     On a ground station against the driver's master:
       export ROS_MASTER_URI=http://DRIVER_HOST:11311
       export ROS_IP=THIS_HOST_IP
       roslaunch deep_ibvs bebop.launch
     Take off with `rostopic pub -1 /bebop/takeoff std_msgs/Empty`; the
     servo hovers (zero twist) whenever it has no plausible target. -->
<launch>
  <arg name="ns" default="bebop"/>
  <arg name="gain" default="constant"/>
  <arg name="config" default="$(find deep_ibvs)/config/ibvs.yaml"/>
  <arg name="image_transport" default="raw" doc="raw (image_raw) or compressed (image_raw/compressed: less WiFi bandwidth)"/>
  <node pkg="deep_ibvs" type="ibvs_node" name="ibvs_node" output="screen">
    <rosparam command="load" file="$(arg config)"/>
    <param name="convention" value="bebop"/>
    <param name="gain" value="$(arg gain)"/>
    <param name="use_odom" value="true"/>
    <param name="image_transport" value="$(arg image_transport)"/>
    <remap from="bebop/image_raw" to="/$(arg ns)/image_raw"/>
    <remap from="bebop/image_raw/compressed" to="/$(arg ns)/image_raw/compressed"/>
    <remap from="bebop/camera_info" to="/$(arg ns)/camera_info"/>
    <remap from="bebop/odom" to="/$(arg ns)/odom"/>
    <remap from="bebop/cmd_vel" to="/$(arg ns)/cmd_vel"/>
  </node>
</launch>
