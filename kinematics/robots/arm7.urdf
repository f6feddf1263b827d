<?xml version="1.0" encoding="utf-8"?>
<!-- A 7-joint arm after the KUKA LBR iiwa 7 R800 (shoulder 340 mm above the base, 400 mm upper arm,
     400 mm forearm, 126 mm wrist to flange): the nominal kinematics of calbench's 7-joint scenario.
     Joint limits are placeholders; links carry no inertia or geometry. -->
<robot name="arm7">
  <link name="base_link"/>
  <link name="link_1"/>
  <link name="link_2"/>
  <link name="link_3"/>
  <link name="link_4"/>
  <link name="link_5"/>
  <link name="link_6"/>
  <link name="link_7"/>
  <link name="flange"/>
  <joint name="joint_1" type="revolute">
    <parent link="base_link"/><child link="link_1"/>
    <origin xyz="0 0 0.15" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.96" upper="2.96" effort="300" velocity="1.7"/>
  </joint>
  <joint name="joint_2" type="revolute">
    <parent link="link_1"/><child link="link_2"/>
    <origin xyz="0 0 0.19" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.09" upper="2.09" effort="300" velocity="1.7"/>
  </joint>
  <joint name="joint_3" type="revolute">
    <parent link="link_2"/><child link="link_3"/>
    <origin xyz="0 0 0.21" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.96" upper="2.96" effort="300" velocity="1.7"/>
  </joint>
  <joint name="joint_4" type="revolute">
    <parent link="link_3"/><child link="link_4"/>
    <origin xyz="0 0 0.19" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <limit lower="-2.09" upper="2.09" effort="300" velocity="1.7"/>
  </joint>
  <joint name="joint_5" type="revolute">
    <parent link="link_4"/><child link="link_5"/>
    <origin xyz="0 0 0.21" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.96" upper="2.96" effort="300" velocity="1.7"/>
  </joint>
  <joint name="joint_6" type="revolute">
    <parent link="link_5"/><child link="link_6"/>
    <origin xyz="0 0 0.19" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.09" upper="2.09" effort="300" velocity="1.7"/>
  </joint>
  <joint name="joint_7" type="revolute">
    <parent link="link_6"/><child link="link_7"/>
    <origin xyz="0 0 0.081" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3.05" upper="3.05" effort="300" velocity="2.3"/>
  </joint>
  <joint name="flange_joint" type="fixed">
    <parent link="link_7"/><child link="flange"/>
    <origin xyz="0.03 0 0.045" rpy="0 0 0"/>
  </joint>
</robot>
