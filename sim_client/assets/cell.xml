<!--
  The sorting cell: UR5 + RG2 on a 0.4 m pedestal, a 1.5 m x 0.3 m conveyor,
  four 200 x 200 mm station tables, a safety barrier at 1.2 m and a person.
  All positions are in the robot base frame projected to the floor (x forward,
  y left, z up), in metres; sources and choices are in docs/sim.md.

  Collision bits (contype / conaffinity):
    1 objects, 2 static environment (floor, belt, tables, barrier),
    4 arm links, 8 gripper, 16 person.
  Objects that have not yet arrived are parked far below the floor with
  collisions off and gravity compensated; sim_client/cell.py activates each one
  on the belt at its arrival time.
-->
<mujoco model="sorting_cell">
  <compiler angle="radian" autolimits="true" inertiafromgeom="true"/>
  <!-- timestep is overwritten from CellConfig.sim_dt at load time. -->
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="1"
          gravity="0 0 -9.81"/>
  <size memory="8M"/>
  <statistic center="0 0 0.6" extent="1.6"/>
  <visual>
    <global offwidth="1280" offheight="960" azimuth="135" elevation="-30"/>
    <quality shadowsize="2048"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/>
  </visual>

  <default>
    <default class="env">
      <geom contype="2" conaffinity="13" friction="0.5 0.005 0.0001"/>
    </default>
    <default class="object">
      <!-- ABS on belt/table: mu 0.5 (static; MuJoCo has one Coulomb coefficient),
           damping ratio 0.36 gives a restitution of about 0.3. -->
      <geom type="box" contype="0" conaffinity="0" friction="0.5 0.005 0.0001"
            solref="0.008 0.36" density="1000"/>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.32 0.34 0.36" rgb2="0.28 0.3 0.32"
             width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="8 8" reflectance="0.05"/>
    <material name="belt" rgba="0.12 0.12 0.13 1"/>
    <material name="high" rgba="0.2 0.65 0.25 1"/>
    <material name="medium" rgba="0.9 0.8 0.15 1"/>
    <material name="low" rgba="0.92 0.92 0.92 1"/>
    <material name="reject" rgba="0.8 0.15 0.12 1"/>
    <material name="barrier" rgba="0.95 0.75 0.1 0.35"/>
  </asset>

  <include file="ur5_rg2.xml"/>

  <worldbody>
    <light name="top" pos="0 0 3" dir="0 0 -1" diffuse="0.6 0.6 0.6" castshadow="true"/>
    <camera name="overview" pos="1.05 -0.85 1.55" mode="targetbody" target="base" fovy="60"/>
    <geom name="floor" class="env" contype="32" conaffinity="1" type="plane" size="2 2 0.05" material="floor"/>
    <geom name="pedestal" class="env" type="cylinder" size="0.09 0.195" pos="0 0 0.195"
          rgba="0.3 0.3 0.32 1"/>

    <!-- Conveyor frame (static) and the moving belt surface. The belt slides along +y;
         cell.py sets its velocity every physics step and wraps its position, so objects
         are carried by real contact friction. -->
    <geom name="conveyor_frame" class="env" type="box" size="0.16 0.75 0.18" pos="0.56 0 0.19"
          rgba="0.35 0.37 0.4 1"/>
    <body name="belt" pos="0.56 0 0.39">
      <joint name="belt" type="slide" axis="0 1 0" damping="0"/>
      <geom name="belt" class="env" type="box" size="0.15 0.75 0.01" mass="20" material="belt"/>
    </body>

    <!-- Station tables, 200 x 200 mm, top at 0.4 m. -->
    <geom name="table_high" class="env" type="box" size="0.1 0.1 0.2" pos="0.3 0.4 0.2" material="high"/>
    <geom name="table_medium" class="env" type="box" size="0.1 0.1 0.2" pos="0.3 -0.4 0.2" material="medium"/>
    <geom name="table_low" class="env" type="box" size="0.1 0.1 0.2" pos="-0.3 -0.4 0.2" material="low"/>
    <geom name="table_reject" class="env" type="box" size="0.1 0.1 0.2" pos="-0.3 0.4 0.2" material="reject"/>

    <!-- Safety barrier: 1.2 m from the base, 1.8 m high, with a 0.8 m access gate at -x. -->
    <geom name="barrier_px" class="env" type="box" size="0.01 1.2 0.9" pos="1.2 0 0.9" material="barrier"/>
    <geom name="barrier_py" class="env" type="box" size="1.2 0.01 0.9" pos="0 1.2 0.9" material="barrier"/>
    <geom name="barrier_ny" class="env" type="box" size="1.2 0.01 0.9" pos="0 -1.2 0.9" material="barrier"/>
    <geom name="barrier_nx_l" class="env" type="box" size="0.01 0.4 0.9" pos="-1.2 0.8 0.9" material="barrier"/>
    <geom name="barrier_nx_r" class="env" type="box" size="0.01 0.4 0.9" pos="-1.2 -0.8 0.9" material="barrier"/>

    <!-- The person: a kinematic (mocap) capsule, 1.75 m tall. -->
    <body name="person" mocap="true" pos="-1.8 0 0">
      <geom name="person" type="capsule" size="0.18 0.7" pos="0 0 0.88" contype="16" conaffinity="12"
            rgba="0.2 0.45 0.85 1"/>
      <geom name="person_head" type="sphere" size="0.11" pos="0 0 1.64" contype="0" conaffinity="0"
            rgba="0.9 0.75 0.6 1"/>
    </body>

    <!-- 12 objects: 5 cubes, 3 long narrow, 2 short wide, 2 short thin prisms (L x W x H / 2). -->
    <body name="obj_0" pos="-3.0 -2.0 -1" gravcomp="1"><freejoint name="obj_0"/>
      <geom name="obj_0" class="object" size="0.025 0.025 0.025" rgba="0.6 0.62 0.66 1"/></body>
    <body name="obj_1" pos="-2.8 -2.0 -1" gravcomp="1"><freejoint name="obj_1"/>
      <geom name="obj_1" class="object" size="0.025 0.025 0.025" rgba="0.6 0.62 0.66 1"/></body>
    <body name="obj_2" pos="-2.6 -2.0 -1" gravcomp="1"><freejoint name="obj_2"/>
      <geom name="obj_2" class="object" size="0.025 0.025 0.025" rgba="0.6 0.62 0.66 1"/></body>
    <body name="obj_3" pos="-2.4 -2.0 -1" gravcomp="1"><freejoint name="obj_3"/>
      <geom name="obj_3" class="object" size="0.025 0.025 0.025" rgba="0.6 0.62 0.66 1"/></body>
    <body name="obj_4" pos="-2.2 -2.0 -1" gravcomp="1"><freejoint name="obj_4"/>
      <geom name="obj_4" class="object" size="0.025 0.025 0.025" rgba="0.6 0.62 0.66 1"/></body>
    <body name="obj_5" pos="-2.0 -2.0 -1" gravcomp="1"><freejoint name="obj_5"/>
      <geom name="obj_5" class="object" size="0.05 0.015 0.015" rgba="0.6 0.62 0.66 1"/></body>
    <body name="obj_6" pos="-1.8 -2.0 -1" gravcomp="1"><freejoint name="obj_6"/>
      <geom name="obj_6" class="object" size="0.05 0.015 0.015" rgba="0.6 0.62 0.66 1"/></body>
    <body name="obj_7" pos="-1.6 -2.0 -1" gravcomp="1"><freejoint name="obj_7"/>
      <geom name="obj_7" class="object" size="0.05 0.015 0.015" rgba="0.6 0.62 0.66 1"/></body>
    <body name="obj_8" pos="-1.4 -2.0 -1" gravcomp="1"><freejoint name="obj_8"/>
      <geom name="obj_8" class="object" size="0.03 0.025 0.015" rgba="0.6 0.62 0.66 1"/></body>
    <body name="obj_9" pos="-1.2 -2.0 -1" gravcomp="1"><freejoint name="obj_9"/>
      <geom name="obj_9" class="object" size="0.03 0.025 0.015" rgba="0.6 0.62 0.66 1"/></body>
    <body name="obj_10" pos="-1.0 -2.0 -1" gravcomp="1"><freejoint name="obj_10"/>
      <geom name="obj_10" class="object" size="0.035 0.0125 0.0075" rgba="0.6 0.62 0.66 1"/></body>
    <body name="obj_11" pos="-0.8 -2.0 -1" gravcomp="1"><freejoint name="obj_11"/>
      <geom name="obj_11" class="object" size="0.035 0.0125 0.0075" rgba="0.6 0.62 0.66 1"/></body>
  </worldbody>

  <!-- Read once per physics step into a buffer (cell.py); the order is SENSORS in model.py. -->
  <sensor>
    <jointactuatorfrc name="tau_shoulder_pan" joint="shoulder_pan"/>
    <jointactuatorfrc name="tau_shoulder_lift" joint="shoulder_lift"/>
    <jointactuatorfrc name="tau_elbow" joint="elbow"/>
    <jointactuatorfrc name="tau_wrist_1" joint="wrist_1"/>
    <jointactuatorfrc name="tau_wrist_2" joint="wrist_2"/>
    <jointactuatorfrc name="tau_wrist_3" joint="wrist_3"/>
    <jointvel name="qd_shoulder_pan" joint="shoulder_pan"/>
    <jointvel name="qd_shoulder_lift" joint="shoulder_lift"/>
    <jointvel name="qd_elbow" joint="elbow"/>
    <jointvel name="qd_wrist_1" joint="wrist_1"/>
    <jointvel name="qd_wrist_2" joint="wrist_2"/>
    <jointvel name="qd_wrist_3" joint="wrist_3"/>
    <actuatorfrc name="f_jaw" actuator="jaw"/>
    <tendonpos name="jaw_opening" tendon="jaw"/>
    <jointvel name="v_finger_right" joint="finger_right"/>
    <jointvel name="v_finger_left" joint="finger_left"/>
    <!-- Collision monitors: any contact of an arm link, or of the gripper with the
         environment or the person, is a collision. -->
    <contact name="c_shoulder" body1="shoulder_link" data="found"/>
    <contact name="c_upper_arm" body1="upper_arm_link" data="found"/>
    <contact name="c_forearm" body1="forearm_link" data="found"/>
    <contact name="c_wrist_1" body1="wrist_1_link" data="found"/>
    <contact name="c_wrist_2" body1="wrist_2_link" data="found"/>
    <contact name="c_wrist_3" body1="wrist_3_link" data="found"/>
    <contact name="c_gripper_housing" body1="gripper" data="found"/>
    <contact name="c_gripper_world" subtree1="gripper" body2="world" data="found"/>
    <contact name="c_gripper_belt" subtree1="gripper" body2="belt" data="found"/>
    <contact name="c_gripper_person" subtree1="gripper" body2="person" data="found"/>
    <!-- Largest contact force on each supporting surface: a part pressed onto a table
         or the belt with more than 50 N is a collision. -->
    <contact name="f_belt" geom1="belt" data="force" reduce="maxforce"/>
    <contact name="f_table_high" geom1="table_high" data="force" reduce="maxforce"/>
    <contact name="f_table_medium" geom1="table_medium" data="force" reduce="maxforce"/>
    <contact name="f_table_low" geom1="table_low" data="force" reduce="maxforce"/>
    <contact name="f_table_reject" geom1="table_reject" data="force" reduce="maxforce"/>
  </sensor>
</mujoco>
