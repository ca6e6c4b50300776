<?xml version="1.0"?>
<!--
  KUKA LBR iiwa 7 R800, written for flexid from published parameters (no meshes, no collision geometry).
  Kinematics and inertial parameters: the Drake description
    RobotLocomotion/drake, manipulation/models/iiwa_description/iiwa7/iiwa7_no_collision.sdf
  (link poses given there in the model frame, converted here to parent-to-child joint origins; axes
  re-expressed in each child frame). Joint torque and velocity limits: KUKA's LBR iiwa brochure, iiwa 7 R800
  column (176/176/110/110/110/40/40 N·m; 98/98/100/130/140/180/180 deg/s). Joint position limits: Drake's.
  The flange frame is 1.266 m above the base at zero angles: joint 6's axis at 1.14 m (0.34 + 0.40 + 0.40)
  plus the R800's 0.126 m to the flange face, i.e. 0.046 m along link 7's axis from its frame at 1.22 m.
-->
<robot name="iiwa7_r800">
  <link name="iiwa_link_0">
    <inertial>
      <origin xyz="-0.013 0 0.07" rpy="0 0 0"/>
      <mass value="3.863"/>
      <inertia ixx="0.0141" ixy="0" ixz="0" iyy="0.0171" iyz="0" izz="0.0178"/>
    </inertial>
  </link>
  <link name="iiwa_link_1">
    <inertial>
      <origin xyz="0 -0.0347 0.113" rpy="0 0 0"/>
      <mass value="2.7025"/>
      <inertia ixx="0.0171" ixy="0" ixz="0" iyy="0.0163" iyz="0" izz="0.006"/>
    </inertial>
  </link>
  <joint name="iiwa_joint_1" type="revolute">
    <parent link="iiwa_link_0"/>
    <child link="iiwa_link_1"/>
    <origin xyz="0 0 0.1575" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.96706" upper="2.96706" effort="176" velocity="1.71042"/>
  </joint>
  <link name="iiwa_link_2">
    <inertial>
      <origin xyz="0 0.0668 0.0344" rpy="0 0 0"/>
      <mass value="2.7258"/>
      <inertia ixx="0.017" ixy="0" ixz="0" iyy="0.0162" iyz="0" izz="0.0061"/>
    </inertial>
  </link>
  <joint name="iiwa_joint_2" type="revolute">
    <parent link="iiwa_link_1"/>
    <child link="iiwa_link_2"/>
    <origin xyz="0 0 0.183" rpy="1.5708 0 -3.14159"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0944" upper="2.0944" effort="176" velocity="1.71042"/>
  </joint>
  <link name="iiwa_link_3">
    <inertial>
      <origin xyz="0 0.0296 0.1265" rpy="0 0 0"/>
      <mass value="3.175"/>
      <inertia ixx="0.025" ixy="0" ixz="0" iyy="0.0238" iyz="0" izz="0.0076"/>
    </inertial>
  </link>
  <joint name="iiwa_joint_3" type="revolute">
    <parent link="iiwa_link_2"/>
    <child link="iiwa_link_3"/>
    <origin xyz="0 0.184 -6.7587e-07" rpy="1.5708 2.65359e-06 -3.14159"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.96706" upper="2.96706" effort="110" velocity="1.74533"/>
  </joint>
  <link name="iiwa_link_4">
    <inertial>
      <origin xyz="0 0.067 0.034" rpy="0 0 0"/>
      <mass value="2.73"/>
      <inertia ixx="0.017" ixy="0" ixz="0" iyy="0.0162" iyz="0" izz="0.0061"/>
    </inertial>
  </link>
  <joint name="iiwa_joint_4" type="revolute">
    <parent link="iiwa_link_3"/>
    <child link="iiwa_link_4"/>
    <origin xyz="0 0 0.2155" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0944" upper="2.0944" effort="110" velocity="2.26893"/>
  </joint>
  <link name="iiwa_link_5">
    <inertial>
      <origin xyz="0.0001 0.021 0.076" rpy="0 0 0"/>
      <mass value="1.69"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.0087" iyz="0" izz="0.00449"/>
    </inertial>
  </link>
  <joint name="iiwa_joint_5" type="revolute">
    <parent link="iiwa_link_4"/>
    <child link="iiwa_link_5"/>
    <origin xyz="0 0.184 -6.7587e-07" rpy="1.5708 -2.65359e-06 3.14159"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.96706" upper="2.96706" effort="110" velocity="2.44346"/>
  </joint>
  <link name="iiwa_link_6">
    <inertial>
      <origin xyz="0 0.0026 0.0005" rpy="0 0 0"/>
      <mass value="1.8"/>
      <inertia ixx="0.0051" ixy="0" ixz="0" iyy="0.0049" iyz="0" izz="0.0035"/>
    </inertial>
  </link>
  <joint name="iiwa_joint_6" type="revolute">
    <parent link="iiwa_link_5"/>
    <child link="iiwa_link_6"/>
    <origin xyz="0 0 0.2155" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.0944" upper="2.0944" effort="40" velocity="3.14159"/>
  </joint>
  <link name="iiwa_link_7">
    <inertial>
      <origin xyz="0 0 0.0294" rpy="0 0 0"/>
      <mass value="0.4"/>
      <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0004" iyz="0" izz="0.0005"/>
    </inertial>
  </link>
  <joint name="iiwa_joint_7" type="revolute">
    <parent link="iiwa_link_6"/>
    <child link="iiwa_link_7"/>
    <origin xyz="0 0.0805 -2.95693e-07" rpy="1.5708 2.65359e-06 -3.14159"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.05433" upper="3.05433" effort="40" velocity="3.14159"/>
  </joint>
  <link name="iiwa_flange"/>
  <joint name="iiwa_flange_joint" type="fixed">
    <parent link="iiwa_link_7"/>
    <child link="iiwa_flange"/>
    <origin xyz="0 0 0.046" rpy="0 0 0"/>
  </joint>
</robot>
