<?xml version="1.0"?>
<!-- KUKA LBR iiwa 14 R820: kinematics, limits and inertials from public descriptions
     (Drake iiwa14_no_collision.urdf, iiwa_stack iiwa14.xacro; limits from the KUKA brochure).
     Visuals are plain cylinders, one per link segment, so viewers can draw the arm without meshes. -->
<robot name="iiwa14">
 <material name="kuka_orange"><color rgba="1.0 0.42 0.04 1.0"/></material>
 <material name="grey"><color rgba="0.6 0.6 0.6 1.0"/></material>
 <link name="world"/>
 <joint name="world_joint" type="fixed"><parent link="world"/><child link="iiwa_link_0"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
 <link name="iiwa_link_0">
  <inertial><origin xyz="-0.1 0 0.07" rpy="0 0 0"/><mass value="5"/><inertia ixx="0.05" ixy="0" ixz="0" iyy="0.06" iyz="0" izz="0.03"/></inertial>
  <visual><origin xyz="0 0 0.07875" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.1575"/></geometry><material name="grey"/></visual>
 </link>
 <link name="iiwa_link_1">
  <inertial><origin xyz="0 -0.03 0.12" rpy="0 0 0"/><mass value="5.76"/><inertia ixx="0.033" ixy="0" ixz="0" iyy="0.0333" iyz="0" izz="0.0123"/></inertial>
  <visual><origin xyz="0 0 0.10125" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.2025"/></geometry><material name="kuka_orange"/></visual>
 </link>
 <link name="iiwa_link_2">
  <inertial><origin xyz="0.0003 0.059 0.042" rpy="0 0 0"/><mass value="6.35"/><inertia ixx="0.0305" ixy="0" ixz="0" iyy="0.0304" iyz="0" izz="0.011"/></inertial>
  <visual><origin xyz="0 0.10225 0" rpy="1.5707963267948966 0 0"/><geometry><cylinder radius="0.06" length="0.2045"/></geometry><material name="grey"/></visual>
 </link>
 <link name="iiwa_link_3">
  <inertial><origin xyz="0 0.03 0.13" rpy="0 0 0"/><mass value="3.5"/><inertia ixx="0.025" ixy="0" ixz="0" iyy="0.0238" iyz="0" izz="0.0076"/></inertial>
  <visual><origin xyz="0 0 0.10775" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.2155"/></geometry><material name="kuka_orange"/></visual>
 </link>
 <link name="iiwa_link_4">
  <inertial><origin xyz="0 0.067 0.034" rpy="0 0 0"/><mass value="3.5"/><inertia ixx="0.017" ixy="0" ixz="0" iyy="0.0164" iyz="0" izz="0.006"/></inertial>
  <visual><origin xyz="0 0.09225 0" rpy="1.5707963267948966 0 0"/><geometry><cylinder radius="0.06" length="0.1845"/></geometry><material name="grey"/></visual>
 </link>
 <link name="iiwa_link_5">
  <inertial><origin xyz="0.0001 0.021 0.076" rpy="0 0 0"/><mass value="3.5"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.0087" iyz="0" izz="0.00449"/></inertial>
  <visual><origin xyz="0 0 0.10775" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.2155"/></geometry><material name="kuka_orange"/></visual>
 </link>
 <link name="iiwa_link_6">
  <inertial><origin xyz="0 0.0006 0.0004" rpy="0 0 0"/><mass value="1.8"/><inertia ixx="0.0049" ixy="0" ixz="0" iyy="0.0047" iyz="0" izz="0.0036"/></inertial>
  <visual><origin xyz="0 0.0405 0" rpy="1.5707963267948966 0 0"/><geometry><cylinder radius="0.06" length="0.081"/></geometry><material name="grey"/></visual>
 </link>
 <link name="iiwa_link_7">
  <inertial><origin xyz="0 0 0.02" rpy="0 0 0"/><mass value="1.2"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  <visual><origin xyz="0 0 0.0225" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.045"/></geometry><material name="kuka_orange"/></visual>
 </link>
 <joint name="iiwa_joint_1" type="revolute">
  <parent link="iiwa_link_0"/><child link="iiwa_link_1"/>
  <origin xyz="0 0 0.1575" rpy="0 0 0"/><axis xyz="0 0 1"/>
  <limit lower="-2.96706" upper="2.96706" effort="320" velocity="1.48353"/>
 </joint>
 <joint name="iiwa_joint_2" type="revolute">
  <parent link="iiwa_link_1"/><child link="iiwa_link_2"/>
  <origin xyz="0 0 0.2025" rpy="1.5707963267948966 0 3.141592653589793"/><axis xyz="0 0 1"/>
  <limit lower="-2.09440" upper="2.09440" effort="320" velocity="1.48353"/>
 </joint>
 <joint name="iiwa_joint_3" type="revolute">
  <parent link="iiwa_link_2"/><child link="iiwa_link_3"/>
  <origin xyz="0 0.2045 0" rpy="1.5707963267948966 0 3.141592653589793"/><axis xyz="0 0 1"/>
  <limit lower="-2.96706" upper="2.96706" effort="176" velocity="1.74533"/>
 </joint>
 <joint name="iiwa_joint_4" type="revolute">
  <parent link="iiwa_link_3"/><child link="iiwa_link_4"/>
  <origin xyz="0 0 0.2155" rpy="1.5707963267948966 0 0"/><axis xyz="0 0 1"/>
  <limit lower="-2.09440" upper="2.09440" effort="176" velocity="1.309"/>
 </joint>
 <joint name="iiwa_joint_5" type="revolute">
  <parent link="iiwa_link_4"/><child link="iiwa_link_5"/>
  <origin xyz="0 0.1845 0" rpy="-1.5707963267948966 3.141592653589793 0"/><axis xyz="0 0 1"/>
  <limit lower="-2.96706" upper="2.96706" effort="110" velocity="2.26893"/>
 </joint>
 <joint name="iiwa_joint_6" type="revolute">
  <parent link="iiwa_link_5"/><child link="iiwa_link_6"/>
  <origin xyz="0 0 0.2155" rpy="1.5707963267948966 0 0"/><axis xyz="0 0 1"/>
  <limit lower="-2.09440" upper="2.09440" effort="40" velocity="2.35619"/>
 </joint>
 <joint name="iiwa_joint_7" type="revolute">
  <parent link="iiwa_link_6"/><child link="iiwa_link_7"/>
  <origin xyz="0 0.081 0" rpy="-1.5707963267948966 3.141592653589793 0"/><axis xyz="0 0 1"/>
  <limit lower="-3.05433" upper="3.05433" effort="40" velocity="2.35619"/>
 </joint>
 <link name="iiwa_link_ee"/>
 <joint name="iiwa_joint_ee" type="fixed"><parent link="iiwa_link_7"/><child link="iiwa_link_ee"/><origin xyz="0 0 0.045" rpy="0 0 0"/></joint>
</robot>
