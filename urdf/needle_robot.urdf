<?xml version="1.0"?>
<!--
  needled: patient-mounted MRI-compatible needle-positioning robot (first prototype).

  The ONE source of geometry for needled (kinematics, collision, 3D view, camera markers).
  Units: metres, radians. Robot frame = base_link: origin on the Joint_0 axis at the base's
  underside, which rests on the skin (the skin plane is z = 0), z up. At all joints zero the
  needle is vertical through the origin.

  Link lengths were not published (thesis ch. 2/5): nominal geometry from SPEC section 1:
  bottom needle guide 20 mm and top guide 100 mm above the skin, 108 mm high, 261 x 208 mm
  footprint, 200 mm needle. Collision and visual geometry are primitives of that size.

  Two serial chains end at the same needle tip (thesis ch. 4, scenario 3):
    chain 1: Joint_0, Joint_1_1, Joint_2_1, Joint_3_1, Joint_4_1 -> needle_tip_1
    chain 2: (Joint_0), Joint_1_2, Joint_2_2, Joint_3_2, Joint_4_2 -> needle_tip_2
  ACTUATED (pneumatic T-26 steppers): Joint_0, Joint_1_1 (two coupled top side motors),
    Joint_1_2 (two coupled bottom side motors), Joint_3_1 (middle motor).
  PASSIVE: Joint_2_1 / Joint_2_2 (needle tilt in the 3 mm holders), Joint_3_2 (bottom middle
    slider), Joint_4_1 / Joint_4_2 (manual needle insertion along the needle).
  Camera markers are fixed frames marker_* with a thin disc visual; the frame origin is the
  centre of the disc's top face (see urdf/README.md).
-->
<robot name="needle_robot">
  <material name="frame_grey"><color rgba="0.78 0.78 0.74 1.0"/></material>
  <material name="carriage_white"><color rgba="0.93 0.93 0.90 1.0"/></material>
  <material name="needle_steel"><color rgba="0.55 0.57 0.60 1.0"/></material>
  <material name="red"><color rgba="0.90 0.10 0.10 1.0"/></material>
  <material name="yellow"><color rgba="0.95 0.85 0.10 1.0"/></material>
  <material name="green"><color rgba="0.10 0.75 0.20 1.0"/></material>
  <material name="blue"><color rgba="0.10 0.30 0.90 1.0"/></material>
  <material name="magenta"><color rgba="0.85 0.10 0.75 1.0"/></material>

  <!-- Fixed base plate on the skin: 261 x 208 x 10 mm with a 120 x 100 mm window the needle
       passes through (four bars). The window edge is the needle-vs-frame collision limit. -->
  <link name="base_link">
    <visual><origin xyz="0 0.077 0.005"/><geometry><box size="0.261 0.054 0.010"/></geometry><material name="frame_grey"/></visual>
    <visual><origin xyz="0 -0.077 0.005"/><geometry><box size="0.261 0.054 0.010"/></geometry><material name="frame_grey"/></visual>
    <visual><origin xyz="0.09525 0 0.005"/><geometry><box size="0.0705 0.100 0.010"/></geometry><material name="frame_grey"/></visual>
    <visual><origin xyz="-0.09525 0 0.005"/><geometry><box size="0.0705 0.100 0.010"/></geometry><material name="frame_grey"/></visual>
    <!-- Reference post at the corner, outside the platform's swept circle: Ref_0 on its top at
         the robot's height, so no rotating part can come between it and the camera. -->
    <visual><origin xyz="0.120 -0.095 0.059"/><geometry><cylinder radius="0.009" length="0.098"/></geometry><material name="frame_grey"/></visual>
    <collision><origin xyz="0.120 -0.095 0.059"/><geometry><cylinder radius="0.009" length="0.098"/></geometry></collision>
    <collision><origin xyz="0 0.077 0.005"/><geometry><box size="0.261 0.054 0.010"/></geometry></collision>
    <collision><origin xyz="0 -0.077 0.005"/><geometry><box size="0.261 0.054 0.010"/></geometry></collision>
    <collision><origin xyz="0.09525 0 0.005"/><geometry><box size="0.0705 0.100 0.010"/></geometry></collision>
    <collision><origin xyz="-0.09525 0 0.005"/><geometry><box size="0.0705 0.100 0.010"/></geometry></collision>
  </link>

  <!-- ACTUATED. Rotation of the whole top platform about the vertical axis (hardware limits). -->
  <joint name="Joint_0" type="revolute">
    <parent link="base_link"/><child link="platform_link"/>
    <origin xyz="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1.34" upper="1.34" effort="5" velocity="0.5"/>
  </joint>

  <!-- Rotating platform: four posts, top rails (upper surface at 108 mm) and bottom rails. -->
  <link name="platform_link">
    <visual><origin xyz="0.090 0.075 0.055"/><geometry><cylinder radius="0.006" length="0.090"/></geometry><material name="frame_grey"/></visual>
    <visual><origin xyz="-0.090 0.075 0.055"/><geometry><cylinder radius="0.006" length="0.090"/></geometry><material name="frame_grey"/></visual>
    <visual><origin xyz="0.090 -0.075 0.055"/><geometry><cylinder radius="0.006" length="0.090"/></geometry><material name="frame_grey"/></visual>
    <visual><origin xyz="-0.090 -0.075 0.055"/><geometry><cylinder radius="0.006" length="0.090"/></geometry><material name="frame_grey"/></visual>
    <visual><origin xyz="0 0.075 0.104"/><geometry><box size="0.190 0.010 0.008"/></geometry><material name="frame_grey"/></visual>
    <visual><origin xyz="0 -0.075 0.104"/><geometry><box size="0.190 0.010 0.008"/></geometry><material name="frame_grey"/></visual>
    <visual><origin xyz="0 0.075 0.020"/><geometry><box size="0.190 0.010 0.008"/></geometry><material name="frame_grey"/></visual>
    <visual><origin xyz="0 -0.075 0.020"/><geometry><box size="0.190 0.010 0.008"/></geometry><material name="frame_grey"/></visual>
    <collision><origin xyz="0.090 0.075 0.055"/><geometry><cylinder radius="0.006" length="0.090"/></geometry></collision>
    <collision><origin xyz="-0.090 0.075 0.055"/><geometry><cylinder radius="0.006" length="0.090"/></geometry></collision>
    <collision><origin xyz="0.090 -0.075 0.055"/><geometry><cylinder radius="0.006" length="0.090"/></geometry></collision>
    <collision><origin xyz="-0.090 -0.075 0.055"/><geometry><cylinder radius="0.006" length="0.090"/></geometry></collision>
    <collision><origin xyz="0 0.075 0.104"/><geometry><box size="0.190 0.010 0.008"/></geometry></collision>
    <collision><origin xyz="0 -0.075 0.104"/><geometry><box size="0.190 0.010 0.008"/></geometry></collision>
    <collision><origin xyz="0 0.075 0.020"/><geometry><box size="0.190 0.010 0.008"/></geometry></collision>
    <collision><origin xyz="0 -0.075 0.020"/><geometry><box size="0.190 0.010 0.008"/></geometry></collision>
  </link>

  <!-- ===== chain 1 (top) ===== -->
  <!-- ACTUATED. Top frame along x: two top side motors coupled on one valve pair. -->
  <joint name="Joint_1_1" type="prismatic">
    <parent link="platform_link"/><child link="top_side_link"/>
    <origin xyz="0 0 0.100"/><axis xyz="1 0 0"/>
    <limit lower="-0.035" upper="0.035" effort="20" velocity="0.02"/>
  </joint>
  <!-- Top side carriage: two bars along y; the middle slider runs between them. -->
  <link name="top_side_link">
    <visual><origin xyz="0.015 0 0"/><geometry><box size="0.008 0.136 0.008"/></geometry><material name="carriage_white"/></visual>
    <visual><origin xyz="-0.015 0 0"/><geometry><box size="0.008 0.136 0.008"/></geometry><material name="carriage_white"/></visual>
    <collision><origin xyz="0.015 0 0"/><geometry><box size="0.008 0.136 0.008"/></geometry></collision>
    <collision><origin xyz="-0.015 0 0"/><geometry><box size="0.008 0.136 0.008"/></geometry></collision>
  </link>
  <!-- PASSIVE. Needle tilt about y in the top holder (its axis passes through the top guide). -->
  <joint name="Joint_2_1" type="revolute">
    <parent link="top_side_link"/><child link="top_tilt_link"/>
    <origin xyz="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.75" upper="0.75" effort="0" velocity="1"/>
  </joint>
  <!-- Empty link between the passive rotation and the middle translation (URDF has no
       combined rotation+translation joint; thesis ch. 5.1). -->
  <link name="top_tilt_link"/>
  <!-- ACTUATED. Middle motor: top middle slider along y, carrying the top needle guide. -->
  <joint name="Joint_3_1" type="prismatic">
    <parent link="top_tilt_link"/><child link="top_middle_link"/>
    <origin xyz="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.03125" upper="0.03125" effort="20" velocity="0.02"/>
  </joint>
  <link name="top_middle_link">
    <visual><origin xyz="0 0 0"/><geometry><box size="0.016 0.020 0.012"/></geometry><material name="carriage_white"/></visual>
    <collision><origin xyz="0 0 0"/><geometry><box size="0.016 0.020 0.012"/></geometry></collision>
  </link>
  <!-- PASSIVE. Needle sliding through the top guide (manual insertion), positive = deeper. -->
  <joint name="Joint_4_1" type="prismatic">
    <parent link="top_middle_link"/><child link="needle_1"/>
    <origin xyz="0 0 0"/><axis xyz="0 0 -1"/>
    <limit lower="-0.020" upper="0.100" effort="0" velocity="0.05"/>
  </joint>
  <!-- The needle: 200 mm long, 2.4 mm diameter (< 3 mm holders); centred on its link frame,
       which is at the top guide when Joint_4_1 = 0. -->
  <link name="needle_1">
    <visual><origin xyz="0 0 0"/><geometry><cylinder radius="0.0012" length="0.200"/></geometry><material name="needle_steel"/></visual>
    <collision><origin xyz="0 0 0"/><geometry><cylinder radius="0.0012" length="0.200"/></geometry></collision>
  </link>

  <!-- ===== chain 2 (bottom), carried by Joint_0 too ===== -->
  <!-- ACTUATED. Bottom frame along x: two bottom side motors coupled on one valve pair. -->
  <joint name="Joint_1_2" type="prismatic">
    <parent link="platform_link"/><child link="bottom_side_link"/>
    <origin xyz="0 0 0.020"/><axis xyz="1 0 0"/>
    <limit lower="-0.035" upper="0.035" effort="20" velocity="0.02"/>
  </joint>
  <!-- Bottom side carriage: two bars along y and an arm with a post reaching outside the top
       frame's footprint, so the yellow marker on it is seen past the top rail. -->
  <link name="bottom_side_link">
    <visual><origin xyz="0.015 0 0"/><geometry><box size="0.008 0.136 0.008"/></geometry><material name="carriage_white"/></visual>
    <visual><origin xyz="-0.015 0 0"/><geometry><box size="0.008 0.136 0.008"/></geometry><material name="carriage_white"/></visual>
    <visual><origin xyz="0 -0.089 0.008"/><geometry><box size="0.016 0.042 0.004"/></geometry><material name="carriage_white"/></visual>
    <visual><origin xyz="0 -0.104 0.0275"/><geometry><cylinder radius="0.008" length="0.035"/></geometry><material name="carriage_white"/></visual>
    <collision><origin xyz="0.015 0 0"/><geometry><box size="0.008 0.136 0.008"/></geometry></collision>
    <collision><origin xyz="-0.015 0 0"/><geometry><box size="0.008 0.136 0.008"/></geometry></collision>
    <collision><origin xyz="0 -0.089 0.008"/><geometry><box size="0.016 0.042 0.004"/></geometry></collision>
    <collision><origin xyz="0 -0.104 0.0275"/><geometry><cylinder radius="0.008" length="0.035"/></geometry></collision>
  </link>
  <!-- PASSIVE. Needle tilt about y in the bottom holder. -->
  <joint name="Joint_2_2" type="revolute">
    <parent link="bottom_side_link"/><child link="bottom_tilt_link"/>
    <origin xyz="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.75" upper="0.75" effort="0" velocity="1"/>
  </joint>
  <link name="bottom_tilt_link"/>
  <!-- PASSIVE. Bottom middle slider along y (follows the needle). -->
  <joint name="Joint_3_2" type="prismatic">
    <parent link="bottom_tilt_link"/><child link="bottom_middle_link"/>
    <origin xyz="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-0.035" upper="0.035" effort="0" velocity="0.05"/>
  </joint>
  <link name="bottom_middle_link">
    <visual><origin xyz="0 0 0"/><geometry><box size="0.016 0.020 0.008"/></geometry><material name="carriage_white"/></visual>
    <collision><origin xyz="0 0 0"/><geometry><box size="0.016 0.020 0.008"/></geometry></collision>
  </link>
  <!-- PASSIVE. The same needle seen from the bottom guide (manual insertion). No geometry:
       needle_1 carries the needle's visual and collision shape. -->
  <joint name="Joint_4_2" type="prismatic">
    <parent link="bottom_middle_link"/><child link="needle_2"/>
    <origin xyz="0 0 0"/><axis xyz="0 0 -1"/>
    <limit lower="-0.020" upper="0.160" effort="0" velocity="0.05"/>
  </joint>
  <link name="needle_2"/>

  <!-- ===== named frames ===== -->
  <joint name="top_guide_joint" type="fixed"><parent link="top_middle_link"/><child link="top_guide"/><origin xyz="0 0 0"/></joint>
  <link name="top_guide"/>
  <joint name="bottom_guide_joint" type="fixed"><parent link="bottom_middle_link"/><child link="bottom_guide"/><origin xyz="0 0 0"/></joint>
  <link name="bottom_guide"/>
  <joint name="needle_tip_1_joint" type="fixed"><parent link="needle_1"/><child link="needle_tip_1"/><origin xyz="0 0 -0.100"/></joint>
  <link name="needle_tip_1"/>
  <joint name="needle_tip_2_joint" type="fixed"><parent link="needle_2"/><child link="needle_tip_2"/><origin xyz="0 0 -0.020"/></joint>
  <link name="needle_tip_2"/>

  <!-- ===== camera markers: flat discs facing +z, 1 mm thick, origin = top-face centre ===== -->
  <!-- Ref_0 (green) on the fixed base's corner post, outside the platform's swept circle. -->
  <joint name="marker_Ref_0_joint" type="fixed"><parent link="base_link"/><child link="marker_Ref_0"/><origin xyz="0.120 -0.095 0.109"/></joint>
  <link name="marker_Ref_0"><visual><origin xyz="0 0 -0.0005"/><geometry><cylinder radius="0.0075" length="0.001"/></geometry><material name="green"/></visual></link>
  <!-- Joint_0 marker (red) on the platform's top rail, 90 deg ahead of Ref_0 at zero, so its
       distance to Ref_0 is monotonic over +-1.34 rad. -->
  <joint name="marker_Joint_0_joint" type="fixed"><parent link="platform_link"/><child link="marker_Joint_0"/><origin xyz="0.0595 0.075 0.109"/></joint>
  <link name="marker_Joint_0"><visual><origin xyz="0 0 -0.0005"/><geometry><cylinder radius="0.0080" length="0.001"/></geometry><material name="red"/></visual></link>
  <!-- Ref_1 (blue) on the platform's top corner, beyond the x range of both side carriages. -->
  <joint name="marker_Ref_1_joint" type="fixed"><parent link="platform_link"/><child link="marker_Ref_1"/><origin xyz="0.088 -0.075 0.109"/></joint>
  <link name="marker_Ref_1"><visual><origin xyz="0 0 -0.0005"/><geometry><cylinder radius="0.0060" length="0.001"/></geometry><material name="blue"/></visual></link>
  <!-- Joint_1_1 marker (red) on the top side carriage. -->
  <joint name="marker_Joint_1_1_joint" type="fixed"><parent link="top_side_link"/><child link="marker_Joint_1_1"/><origin xyz="-0.015 -0.045 0.005"/></joint>
  <link name="marker_Joint_1_1"><visual><origin xyz="0 0 -0.0005"/><geometry><cylinder radius="0.0065" length="0.001"/></geometry><material name="red"/></visual></link>
  <!-- Ref_2 (blue) on the top side carriage, beyond the middle slider's y range. -->
  <joint name="marker_Ref_2_joint" type="fixed"><parent link="top_side_link"/><child link="marker_Ref_2"/><origin xyz="0.015 -0.060 0.005"/></joint>
  <link name="marker_Ref_2"><visual><origin xyz="0 0 -0.0005"/><geometry><cylinder radius="0.0055" length="0.001"/></geometry><material name="blue"/></visual></link>
  <!-- Joint_3_1 marker (red) on the Joint_2_1 axis (offset along y only from the top guide),
       so the passive tilt does not move it. -->
  <joint name="marker_Joint_3_1_joint" type="fixed"><parent link="top_middle_link"/><child link="marker_Joint_3_1"/><origin xyz="0 -0.022 0"/></joint>
  <link name="marker_Joint_3_1"><visual><origin xyz="0 0 -0.0005"/><geometry><cylinder radius="0.0050" length="0.001"/></geometry><material name="red"/></visual></link>
  <!-- Joint_1_2 marker (yellow) on the bottom carriage's arm post, outside the top frame. -->
  <joint name="marker_Joint_1_2_joint" type="fixed"><parent link="bottom_side_link"/><child link="marker_Joint_1_2"/><origin xyz="0 -0.104 0.046"/></joint>
  <link name="marker_Joint_1_2"><visual><origin xyz="0 0 -0.0005"/><geometry><cylinder radius="0.0070" length="0.001"/></geometry><material name="yellow"/></visual></link>
  <!-- OPTIONAL needle-hub marker (magenta): a flag on the needle's hub, its face 1 mm above
       the needle's top end and facing up the needle, so the camera measures the hand's push
       (Joint_4_1) live. Its distance to the Joint_3_1 marker depends on Joint_4_1 alone: both
       ride the top middle carriage, after the tilt. The flag stands 15 mm off the needle on
       the side away from the Joint_3_1 and Joint_1_1 markers: centred on the needle it hid
       one of them from the camera in ~2 % of poses. The needle is in the guides only while
       it is inserted, so this marker is not always seen. -->
  <joint name="marker_Joint_4_1_joint" type="fixed"><parent link="needle_1"/><child link="marker_Joint_4_1"/><origin xyz="0 0.015 0.101"/></joint>
  <link name="marker_Joint_4_1"><visual><origin xyz="0 0 -0.0005"/><geometry><cylinder radius="0.00575" length="0.001"/></geometry><material name="magenta"/></visual></link>
</robot>
