<?xml version="1.0"?>
<!--
  Dobot Nova 2, written for this project from the published kinematics (joint origins, axes and
  ranges; see shared/notes/dobot-nova2.md section 3). Geometry is primitive (cylinders/boxes) and only
  roughly matches the arm. Limits: J1 and J4-J6 +-360 deg, J2 +-180 deg, J3 +-156 deg (conservative;
  the vendor file allows +-159.9 deg); 135 deg/s on every joint. Effort is a placeholder.
  Right angles are written as pi/2 at full double precision.
-->
<robot name="nova2">
  <material name="nova_white"><color rgba="0.90 0.91 0.92 1.0"/></material>
  <material name="nova_grey"><color rgba="0.35 0.36 0.38 1.0"/></material>

  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.003" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.004"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <geometry><cylinder radius="0.065" length="0.08"/></geometry>
      <material name="nova_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <geometry><cylinder radius="0.065" length="0.08"/></geometry>
    </collision>
  </link>

  <!-- Link1: the column up to the shoulder, and the shoulder drum along the J2 axis (-y1). -->
  <link name="Link1">
    <inertial>
      <origin xyz="0 0 -0.07" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.003" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.002"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.0717" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.1434"/></geometry>
      <material name="nova_white"/>
    </visual>
    <visual>
      <origin xyz="0 -0.02 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.055" length="0.12"/></geometry>
      <material name="nova_white"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.0717" rpy="0 0 0"/>
      <geometry><cylinder radius="0.055" length="0.1434"/></geometry>
    </collision>
    <collision>
      <origin xyz="0 -0.02 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.055" length="0.12"/></geometry>
    </collision>
  </link>

  <!-- Link2: the upper arm, 0.28 m along -x2. -->
  <link name="Link2">
    <inertial>
      <origin xyz="-0.14 0 0" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.015" iyz="0" izz="0.015"/>
    </inertial>
    <visual>
      <origin xyz="-0.14 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.05" length="0.28"/></geometry>
      <material name="nova_white"/>
    </visual>
    <collision>
      <origin xyz="-0.14 0 0" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.05" length="0.28"/></geometry>
    </collision>
  </link>

  <!-- Link3: the elbow drum along z3 (0.1175 m offset) and the forearm, 0.225 m along -x3. -->
  <link name="Link3">
    <inertial>
      <origin xyz="-0.11 0 0.1175" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.006" iyz="0" izz="0.006"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.055" rpy="0 0 0"/>
      <geometry><cylinder radius="0.048" length="0.13"/></geometry>
      <material name="nova_white"/>
    </visual>
    <visual>
      <origin xyz="-0.1125 0 0.1175" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.045" length="0.225"/></geometry>
      <material name="nova_white"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.055" rpy="0 0 0"/>
      <geometry><cylinder radius="0.048" length="0.13"/></geometry>
    </collision>
    <collision>
      <origin xyz="-0.1125 0 0.1175" rpy="0 1.5707963267948966 0"/>
      <geometry><cylinder radius="0.045" length="0.225"/></geometry>
    </collision>
  </link>

  <!-- Link4: wrist 1, 0.12 m along -y4 to the J5 axis. -->
  <link name="Link4">
    <inertial>
      <origin xyz="0 -0.06 0" rpy="0 0 0"/>
      <mass value="0.6"/>
      <inertia ixx="0.0008" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0008"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.06 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.042" length="0.12"/></geometry>
      <material name="nova_grey"/>
    </visual>
    <collision>
      <origin xyz="0 -0.06 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.042" length="0.12"/></geometry>
    </collision>
  </link>

  <!-- Link5: wrist 2, 0.088 m along +y5 to the flange. -->
  <link name="Link5">
    <inertial>
      <origin xyz="0 0.044 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0005" ixy="0" ixz="0" iyy="0.0004" iyz="0" izz="0.0005"/>
    </inertial>
    <visual>
      <origin xyz="0 0.044 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.042" length="0.088"/></geometry>
      <material name="nova_white"/>
    </visual>
    <collision>
      <origin xyz="0 0.044 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.042" length="0.088"/></geometry>
    </collision>
  </link>

  <!-- Link6: the flange disc, ending at the Link6 origin (the tool mounts along +z6). -->
  <link name="Link6">
    <inertial>
      <origin xyz="0 0 -0.01" rpy="0 0 0"/>
      <mass value="0.2"/>
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0001"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.02"/></geometry>
      <material name="nova_grey"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.04" length="0.02"/></geometry>
    </collision>
  </link>

  <joint name="joint1" type="revolute">
    <parent link="base_link"/><child link="Link1"/>
    <origin xyz="0 0 0.2234" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="50" velocity="2.356194490192345"/>
  </joint>
  <joint name="joint2" type="revolute">
    <parent link="Link1"/><child link="Link2"/>
    <origin xyz="0 0 0" rpy="1.5707963267948966 1.5707963267948966 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.141592653589793" upper="3.141592653589793" effort="50" velocity="2.356194490192345"/>
  </joint>
  <joint name="joint3" type="revolute">
    <parent link="Link2"/><child link="Link3"/>
    <origin xyz="-0.28 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.722713633111154" upper="2.722713633111154" effort="30" velocity="2.356194490192345"/>
  </joint>
  <joint name="joint4" type="revolute">
    <parent link="Link3"/><child link="Link4"/>
    <origin xyz="-0.22501 0 0.1175" rpy="0 0 -1.5707963267948966"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="10" velocity="2.356194490192345"/>
  </joint>
  <joint name="joint5" type="revolute">
    <parent link="Link4"/><child link="Link5"/>
    <origin xyz="0 -0.12 0" rpy="1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="10" velocity="2.356194490192345"/>
  </joint>
  <joint name="joint6" type="revolute">
    <parent link="Link5"/><child link="Link6"/>
    <origin xyz="0 0.088004 0" rpy="-1.5707963267948966 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.283185307179586" upper="6.283185307179586" effort="10" velocity="2.356194490192345"/>
  </joint>
</robot>
