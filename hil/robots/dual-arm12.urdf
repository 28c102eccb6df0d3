<?xml version="1.0"?>
<!-- Builtin dual-arm robot: two small 6-DOF arms (base yaw, shoulder, elbow, wrist roll,
     wrist pitch, flange roll) on one fixed torso, 12 revolute joints. Each arm reaches 0.75 m
     (0.30 m upper arm, 0.25 m forearm, 0.14 m spherical wrist, 0.06 m to the tool) and moves
     6.8 kg; every link is a solid cylinder with its own inertia. The base yaw axes stand 0.22 m
     left and right of the torso axis; the shoulders are 0.70 m up. With q = 0 both arms are horizontal along +x, where
     gravity loads the shoulders most. Pinocchio orders the joints depth first: left_* then
     right_*. Tool frames: left_tool0, right_tool0. -->
<robot name="dual-arm12">
  <link name="base_link">
    <inertial><origin xyz="0 0 0.25"/><mass value="15.0"/>
      <inertia ixx="0.35" iyy="0.35" izz="0.12" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="left_mount" type="fixed">
    <parent link="base_link"/><child link="left_link0"/>
    <origin xyz="0 0.22 0.50"/>
  </joint>
  <link name="left_link0">
    <inertial><origin xyz="0 0 0.05"/><mass value="1.0"/>
      <inertia ixx="0.002" iyy="0.002" izz="0.0013" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="left_base_yaw" type="revolute">
    <parent link="left_link0"/><child link="left_link1"/>
    <origin xyz="0 0 0.10"/><axis xyz="0 0 1"/>
    <limit lower="-3.1" upper="3.1" effort="40" velocity="3.0"/>
  </joint>
  <link name="left_link1">
    <inertial><origin xyz="0 0 0.05"/><mass value="1.8"/>
      <inertia ixx="0.002625" iyy="0.002625" izz="0.00225" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="left_shoulder" type="revolute">
    <parent link="left_link1"/><child link="left_link2"/>
    <origin xyz="0 0 0.10"/><axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" effort="60" velocity="3.0"/>
  </joint>
  <link name="left_link2">
    <inertial><origin xyz="0.15 0 0"/><mass value="2.2"/>
      <inertia ixx="0.00176" iyy="0.01738" izz="0.01738" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="left_elbow" type="revolute">
    <parent link="left_link2"/><child link="left_link3"/>
    <origin xyz="0.30 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.8" upper="2.8" effort="30" velocity="3.5"/>
  </joint>
  <link name="left_link3">
    <inertial><origin xyz="0.125 0 0"/><mass value="1.4"/>
      <inertia ixx="0.0008575" iyy="0.00772042" izz="0.00772042" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="left_wrist_roll" type="revolute">
    <parent link="left_link3"/><child link="left_link4"/>
    <origin xyz="0.25 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-3.1" upper="3.1" effort="12" velocity="5.0"/>
  </joint>
  <link name="left_link4">
    <inertial><origin xyz="0.04 0 0"/><mass value="0.6"/>
      <inertia ixx="0.00027" iyy="0.000455" izz="0.000455" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="left_wrist_pitch" type="revolute">
    <parent link="left_link4"/><child link="left_link5"/>
    <origin xyz="0.08 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.2" upper="2.2" effort="12" velocity="5.0"/>
  </joint>
  <link name="left_link5">
    <inertial><origin xyz="0.03 0 0"/><mass value="0.5"/>
      <inertia ixx="0.000225" iyy="0.0002625" izz="0.0002625" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="left_flange_roll" type="revolute">
    <parent link="left_link5"/><child link="left_link6"/>
    <origin xyz="0.06 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-3.1" upper="3.1" effort="8" velocity="6.0"/>
  </joint>
  <link name="left_link6">
    <inertial><origin xyz="0.02 0 0"/><mass value="0.3"/>
      <inertia ixx="0.000135" iyy="0.0001075" izz="0.0001075" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="left_tool_fixed" type="fixed">
    <parent link="left_link6"/><child link="left_tool0"/>
    <origin xyz="0.06 0 0"/>
  </joint>
  <link name="left_tool0"/>
  <joint name="right_mount" type="fixed">
    <parent link="base_link"/><child link="right_link0"/>
    <origin xyz="0 -0.22 0.50"/>
  </joint>
  <link name="right_link0">
    <inertial><origin xyz="0 0 0.05"/><mass value="1.0"/>
      <inertia ixx="0.002" iyy="0.002" izz="0.0013" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="right_base_yaw" type="revolute">
    <parent link="right_link0"/><child link="right_link1"/>
    <origin xyz="0 0 0.10"/><axis xyz="0 0 1"/>
    <limit lower="-3.1" upper="3.1" effort="40" velocity="3.0"/>
  </joint>
  <link name="right_link1">
    <inertial><origin xyz="0 0 0.05"/><mass value="1.8"/>
      <inertia ixx="0.002625" iyy="0.002625" izz="0.00225" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="right_shoulder" type="revolute">
    <parent link="right_link1"/><child link="right_link2"/>
    <origin xyz="0 0 0.10"/><axis xyz="0 1 0"/>
    <limit lower="-2.5" upper="2.5" effort="60" velocity="3.0"/>
  </joint>
  <link name="right_link2">
    <inertial><origin xyz="0.15 0 0"/><mass value="2.2"/>
      <inertia ixx="0.00176" iyy="0.01738" izz="0.01738" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="right_elbow" type="revolute">
    <parent link="right_link2"/><child link="right_link3"/>
    <origin xyz="0.30 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.8" upper="2.8" effort="30" velocity="3.5"/>
  </joint>
  <link name="right_link3">
    <inertial><origin xyz="0.125 0 0"/><mass value="1.4"/>
      <inertia ixx="0.0008575" iyy="0.00772042" izz="0.00772042" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="right_wrist_roll" type="revolute">
    <parent link="right_link3"/><child link="right_link4"/>
    <origin xyz="0.25 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-3.1" upper="3.1" effort="12" velocity="5.0"/>
  </joint>
  <link name="right_link4">
    <inertial><origin xyz="0.04 0 0"/><mass value="0.6"/>
      <inertia ixx="0.00027" iyy="0.000455" izz="0.000455" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="right_wrist_pitch" type="revolute">
    <parent link="right_link4"/><child link="right_link5"/>
    <origin xyz="0.08 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.2" upper="2.2" effort="12" velocity="5.0"/>
  </joint>
  <link name="right_link5">
    <inertial><origin xyz="0.03 0 0"/><mass value="0.5"/>
      <inertia ixx="0.000225" iyy="0.0002625" izz="0.0002625" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="right_flange_roll" type="revolute">
    <parent link="right_link5"/><child link="right_link6"/>
    <origin xyz="0.06 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-3.1" upper="3.1" effort="8" velocity="6.0"/>
  </joint>
  <link name="right_link6">
    <inertial><origin xyz="0.02 0 0"/><mass value="0.3"/>
      <inertia ixx="0.000135" iyy="0.0001075" izz="0.0001075" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="right_tool_fixed" type="fixed">
    <parent link="right_link6"/><child link="right_tool0"/>
    <origin xyz="0.06 0 0"/>
  </joint>
  <link name="right_tool0"/>
</robot>
