<?xml version="1.0"?>
<!-- DARC's own model of the Fetch mobile manipulator, written from shared/fetch_kinematics.md
     (joint placements, axes, limits, masses). Primitive shapes only: boxes and cylinders whose
     sizes approximate the real links for visuals and self-collision checks. Wheel masses and
     inertias are not in the figures and are placeholders (they do not enter the kinematics). -->
<robot name="fetch_darc">
  <link name="base_link">
    <inertial><origin xyz="-0.0036 0 0.0014" rpy="0 0 0"/><mass value="70.1294"/>
      <inertia ixx="1.225" ixy="0" ixz="0" iyy="1.2853" iyz="0" izz="0.987"/></inertial>
    <visual><origin xyz="0 0 0.19" rpy="0 0 0"/><geometry><cylinder radius="0.28" length="0.34"/></geometry></visual>
    <collision><origin xyz="0 0 0.19" rpy="0 0 0"/><geometry><cylinder radius="0.28" length="0.34"/></geometry></collision>
  </link>
  <link name="r_wheel_link">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="4.3542"/>
      <inertia ixx="0.0045" ixy="0" ixz="0" iyy="0.0052" iyz="0" izz="0.0045"/></inertial>
    <visual><origin xyz="0 0 0" rpy="1.5708 0 0"/><geometry><cylinder radius="0.0613" length="0.05"/></geometry></visual>
    <collision><origin xyz="0 0 0" rpy="1.5708 0 0"/><geometry><cylinder radius="0.0613" length="0.05"/></geometry></collision>
  </link>
  <link name="l_wheel_link">
    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="4.3542"/>
      <inertia ixx="0.0045" ixy="0" ixz="0" iyy="0.0052" iyz="0" izz="0.0045"/></inertial>
    <visual><origin xyz="0 0 0" rpy="1.5708 0 0"/><geometry><cylinder radius="0.0613" length="0.05"/></geometry></visual>
    <collision><origin xyz="0 0 0" rpy="1.5708 0 0"/><geometry><cylinder radius="0.0613" length="0.05"/></geometry></collision>
  </link>
  <link name="torso_lift_link">
    <inertial><origin xyz="-0.0013 -0.0009 0.2935" rpy="0 0 0"/><mass value="10.7796"/>
      <inertia ixx="0.3354" ixy="0" ixz="0" iyy="0.3354" iyz="0" izz="0.0954"/></inertial>
    <visual><origin xyz="-0.02 0 0.36" rpy="0 0 0"/><geometry><box size="0.18 0.28 0.72"/></geometry></visual>
    <collision><origin xyz="-0.02 0 0.36" rpy="0 0 0"/><geometry><box size="0.18 0.28 0.72"/></geometry></collision>
  </link>
  <link name="shoulder_pan_link">
    <inertial><origin xyz="0.0927 -0.0056 0.0564" rpy="0 0 0"/><mass value="2.5587"/>
      <inertia ixx="0.0043" ixy="0" ixz="0" iyy="0.0087" iyz="0" izz="0.0087"/></inertial>
    <visual><origin xyz="0.06 0 0.06" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.12"/></geometry></visual>
    <collision><origin xyz="0.06 0 0.06" rpy="0 0 0"/><geometry><cylinder radius="0.06" length="0.12"/></geometry></collision>
  </link>
  <link name="shoulder_lift_link">
    <inertial><origin xyz="0.1432 0.0072 -0.0001" rpy="0 0 0"/><mass value="2.6615"/>
      <inertia ixx="0.0028" ixy="0" ixz="0" iyy="0.0111" iyz="0" izz="0.0112"/></inertial>
    <visual><origin xyz="0.11 0 0" rpy="0 0 0"/><geometry><box size="0.20 0.11 0.11"/></geometry></visual>
    <collision><origin xyz="0.11 0 0" rpy="0 0 0"/><geometry><box size="0.20 0.11 0.11"/></geometry></collision>
  </link>
  <link name="upperarm_roll_link">
    <inertial><origin xyz="0.1165 0.0014 0" rpy="0 0 0"/><mass value="2.3311"/>
      <inertia ixx="0.0019" ixy="0" ixz="0" iyy="0.0045" iyz="0" izz="0.0047"/></inertial>
    <visual><origin xyz="0.07 0 0" rpy="0 0 0"/><geometry><box size="0.12 0.10 0.10"/></geometry></visual>
    <collision><origin xyz="0.07 0 0" rpy="0 0 0"/><geometry><box size="0.12 0.10 0.10"/></geometry></collision>
  </link>
  <link name="elbow_flex_link">
    <inertial><origin xyz="0.1279 0.0073 0" rpy="0 0 0"/><mass value="2.1299"/>
      <inertia ixx="0.0024" ixy="0" ixz="0" iyy="0.0082" iyz="0" izz="0.0084"/></inertial>
    <visual><origin xyz="0.10 0 0" rpy="0 0 0"/><geometry><box size="0.18 0.10 0.10"/></geometry></visual>
    <collision><origin xyz="0.10 0 0" rpy="0 0 0"/><geometry><box size="0.18 0.10 0.10"/></geometry></collision>
  </link>
  <link name="forearm_roll_link">
    <inertial><origin xyz="0.1097 -0.0266 0" rpy="0 0 0"/><mass value="1.6563"/>
      <inertia ixx="0.0016" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.0035"/></inertial>
    <visual><origin xyz="0.06 0 0" rpy="0 0 0"/><geometry><box size="0.10 0.09 0.09"/></geometry></visual>
    <collision><origin xyz="0.06 0 0" rpy="0 0 0"/><geometry><box size="0.10 0.09 0.09"/></geometry></collision>
  </link>
  <link name="wrist_flex_link">
    <inertial><origin xyz="0.0882 0.0009 -0.0001" rpy="0 0 0"/><mass value="1.725"/>
      <inertia ixx="0.0018" ixy="0" ixz="0" iyy="0.0042" iyz="0" izz="0.0042"/></inertial>
    <visual><origin xyz="0.07 0 0" rpy="0 0 0"/><geometry><box size="0.12 0.08 0.08"/></geometry></visual>
    <collision><origin xyz="0.07 0 0" rpy="0 0 0"/><geometry><box size="0.12 0.08 0.08"/></geometry></collision>
  </link>
  <link name="wrist_roll_link">
    <inertial><origin xyz="0.0095 0.0004 -0.0002" rpy="0 0 0"/><mass value="0.1354"/>
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0001"/></inertial>
    <visual><origin xyz="0.015 0 0" rpy="0 1.5708 0"/><geometry><cylinder radius="0.035" length="0.03"/></geometry></visual>
    <collision><origin xyz="0.015 0 0" rpy="0 1.5708 0"/><geometry><cylinder radius="0.035" length="0.03"/></geometry></collision>
  </link>
  <link name="gripper_link">
    <inertial><origin xyz="-0.09 -0.0001 -0.0017" rpy="0 0 0"/><mass value="1.5175"/>
      <inertia ixx="0.0013" ixy="0" ixz="0" iyy="0.0019" iyz="0" izz="0.0024"/></inertial>
    <visual><origin xyz="-0.07 0 0" rpy="0 0 0"/><geometry><box size="0.12 0.12 0.06"/></geometry></visual>
    <collision><origin xyz="-0.07 0 0" rpy="0 0 0"/><geometry><box size="0.12 0.12 0.06"/></geometry></collision>
  </link>
  <joint name="torso_lift_joint" type="prismatic">
    <parent link="base_link"/><child link="torso_lift_link"/>
    <origin xyz="-0.086875 0 0.37743" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="0.38615" velocity="0.1" effort="450.0"/>
  </joint>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="torso_lift_link"/><child link="shoulder_pan_link"/>
    <origin xyz="0.119525 0 0.34858" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.6056" upper="1.6056" velocity="1.256" effort="33.82"/>
  </joint>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_pan_link"/><child link="shoulder_lift_link"/>
    <origin xyz="0.117 0 0.06" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.221" upper="1.518" velocity="1.454" effort="131.76"/>
  </joint>
  <joint name="upperarm_roll_joint" type="continuous">
    <parent link="shoulder_lift_link"/><child link="upperarm_roll_link"/>
    <origin xyz="0.219 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit velocity="1.571" effort="76.94"/>
  </joint>
  <joint name="elbow_flex_joint" type="revolute">
    <parent link="upperarm_roll_link"/><child link="elbow_flex_link"/>
    <origin xyz="0.133 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.251" upper="2.251" velocity="1.521" effort="66.18"/>
  </joint>
  <joint name="forearm_roll_joint" type="continuous">
    <parent link="elbow_flex_link"/><child link="forearm_roll_link"/>
    <origin xyz="0.197 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit velocity="1.571" effort="29.35"/>
  </joint>
  <joint name="wrist_flex_joint" type="revolute">
    <parent link="forearm_roll_link"/><child link="wrist_flex_link"/>
    <origin xyz="0.1245 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.16" upper="2.16" velocity="2.268" effort="25.7"/>
  </joint>
  <joint name="wrist_roll_joint" type="continuous">
    <parent link="wrist_flex_link"/><child link="wrist_roll_link"/>
    <origin xyz="0.1385 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit velocity="2.268" effort="7.36"/>
  </joint>
  <joint name="gripper_axis" type="fixed">
    <parent link="wrist_roll_link"/><child link="gripper_link"/>
    <origin xyz="0.16645 0 0" rpy="0 0 0"/>
  </joint>
  <joint name="r_wheel_joint" type="continuous">
    <parent link="base_link"/><child link="r_wheel_link"/>
    <origin xyz="0.0012914 -0.18738 0.055325" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit velocity="17.4" effort="8.85"/>
  </joint>
  <joint name="l_wheel_joint" type="continuous">
    <parent link="base_link"/><child link="l_wheel_link"/>
    <origin xyz="0.0012914 0.18738 0.055325" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit velocity="17.4" effort="8.85"/>
  </joint>
</robot>
