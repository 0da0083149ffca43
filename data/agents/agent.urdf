<?xml version="1.0"?>
<!-- The default exploration agent: a cylinder body 0.18 m in radius and 1.5 m
     tall (Habitat/ANS-style), with an RGB-D camera 1.25 m above the floor
     looking forward. URDF frame: Z up, X forward. Part of this project
     (MIT OR Apache-2.0). -->
<robot name="explorer">
  <link name="base_footprint"/>
  <link name="base_link">
    <collision>
      <origin xyz="0 0 0.75" rpy="0 0 0"/>
      <geometry>
        <cylinder radius="0.18" length="1.5"/>
      </geometry>
    </collision>
  </link>
  <link name="camera_link"/>
  <joint name="base_joint" type="fixed">
    <parent link="base_footprint"/>
    <child link="base_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="camera_joint" type="fixed">
    <parent link="base_link"/>
    <child link="camera_link"/>
    <origin xyz="0 0 1.25" rpy="0 0 0"/>
  </joint>
</robot>
