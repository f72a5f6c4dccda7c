<!-- The paper's experiment (section IV) in a chosen world, recorded for
     `deep_ibvs report BAG`: start (-1, -2.5, 1.5), goal (0, -0.8, 1). -->
<launch>
  <arg name="world" default="ideal" doc="ideal, occlusion, illumination, markers, clutter or background"/>
  <arg name="gain" default="constant"/>
  <arg name="bag" default="/tmp/deep_ibvs_$(arg world).bag"/>
  <arg name="rviz" default="false"/>
  <include file="$(find deep_ibvs)/launch/sim.launch">
    <arg name="world" value="$(arg world)"/>
    <arg name="gain" value="$(arg gain)"/>
    <arg name="record" value="true"/>
    <arg name="bag" value="$(arg bag)"/>
    <arg name="rviz" value="$(arg rviz)"/>
  </include>
</launch>
