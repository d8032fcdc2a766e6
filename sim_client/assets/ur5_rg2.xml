<!--
  UR5 (CB-series kinematics) with an RG2-like parallel-jaw gripper.

  Kinematics follow the standard DH table (docs/sim.md, sim_client/kinematics.py):
    d1 = 0.089159, a2 = -0.425, a3 = -0.39225, d4 = 0.10915, d5 = 0.09465, d6 = 0.0823
    alpha = (pi/2, 0, 0, pi/2, -pi/2, 0)
  Body k holds joint k, rotating about its local z axis; the child frame sits at
  Tz(d_k) Tx(a_k) Rx(alpha_k), exactly the DH transform at theta = 0.
  Link masses are the datasheet values; inertias come from the primitive geoms.
  The lateral offsets of the real links (0.13585 m shoulder, -0.1197 m elbow)
  only move the collision shapes along the parallel joint axes: they sum into d4.

  Joint servo: one affine actuator per joint,
    tau = kp (ctrl - q) - kv qdot,   ctrl = q_ref + (kv / kp) qdot_ref,
  i.e. a PD servo with velocity feed-forward. Gravity compensation is routed
  through the actuators (actuatorgravcomp) and the total joint torque is clamped
  to the datasheet limits with actuatorfrcrange, so the energy the arm spends
  holding itself up is counted and limited like a real drive's.
-->
<mujoco model="ur5_rg2">
  <default>
    <default class="arm">
      <joint armature="0.1" damping="1.0" actuatorgravcomp="true"/>
      <geom type="capsule" contype="4" conaffinity="19" rgba="0.62 0.66 0.72 1" group="2"/>
      <default class="wrist">
        <joint armature="0.05" damping="0.2"/>
      </default>
    </default>
    <default class="gripper">
      <geom contype="8" conaffinity="19" rgba="0.15 0.15 0.17 1" group="2"/>
      <joint type="slide" armature="0.1" damping="5" range="0 0.055"/>
      <default class="pad">
        <!-- Rubber pads, mu = 0.6: a 2 x 2 grid of sphere contacts per finger, 16 mm apart
             in depth and 12 mm in height (the TCP is 2 mm above the upper row), so friction
             couples resist turning in the grip. priority makes the pad contact parameters, not
             the bouncier part ones, govern the grip (less soft-friction creep). -->
        <geom type="sphere" size="0.004" friction="0.6 0.005 0.0001" condim="3" priority="1"
              solref="0.004 1" solimp="0.95 0.99 0.001" rgba="0.9 0.4 0.1 1" mass="0.002"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base" pos="0 0 0.4">
      <geom name="base_housing" type="cylinder" size="0.075 0.02" pos="0 0 0.02"
            contype="0" conaffinity="0" rgba="0.25 0.27 0.3 1" group="2"/>
      <body name="shoulder_link" childclass="arm" gravcomp="1">
        <joint name="shoulder_pan" range="-6.283185 6.283185" actuatorfrcrange="-150 150"/>
        <geom name="shoulder_col" type="cylinder" size="0.06 0.045" pos="0 0 0.05" mass="2.2"/>
        <geom name="shoulder_hub" type="cylinder" fromto="0 0.03 0.089159 0 -0.075 0.089159"
              size="0.06" mass="1.5"/>
        <body name="upper_arm_link" pos="0 0 0.089159" quat="0.70710678 0.70710678 0 0" gravcomp="1">
          <joint name="shoulder_lift" range="-6.283185 6.283185" actuatorfrcrange="-150 150"/>
          <geom name="upper_arm" fromto="-0.02 0 0.13585 -0.405 0 0.13585" size="0.05" mass="6.0"/>
          <geom name="shoulder_joint" type="cylinder" fromto="0 0 0.07 0 0 0.19" size="0.06" mass="1.2"/>
          <geom name="elbow_joint" type="cylinder" fromto="-0.425 0 0.02 -0.425 0 0.17" size="0.055"
                mass="1.193"/>
          <body name="forearm_link" pos="-0.425 0 0" gravcomp="1">
            <joint name="elbow" range="-6.283185 6.283185" actuatorfrcrange="-150 150"/>
            <geom name="forearm" fromto="-0.03 0 0.01615 -0.36 0 0.01615" size="0.038" mass="1.8"/>
            <geom name="wrist1_hub" type="cylinder" fromto="-0.39225 0 -0.02 -0.39225 0 0.06"
                  size="0.04" mass="0.475"/>
            <body name="wrist_1_link" pos="-0.39225 0 0" gravcomp="1">
              <joint name="wrist_1" class="wrist" range="-6.283185 6.283185" actuatorfrcrange="-28 28"/>
              <geom name="wrist1" type="cylinder" fromto="0 0 0.06 0 0 0.13" size="0.038" mass="1.219"/>
              <body name="wrist_2_link" pos="0 0 0.10915" quat="0.70710678 0.70710678 0 0" gravcomp="1">
                <joint name="wrist_2" class="wrist" range="-6.283185 6.283185" actuatorfrcrange="-28 28"/>
                <geom name="wrist2" type="cylinder" fromto="0 0 0.03 0 0 0.12" size="0.038" mass="1.219"/>
                <body name="wrist_3_link" pos="0 0 0.09465" quat="0.70710678 -0.70710678 0 0" gravcomp="1">
                  <joint name="wrist_3" class="wrist" range="-6.283185 6.283185" actuatorfrcrange="-28 28"/>
                  <geom name="wrist3" type="cylinder" fromto="0 0 0.03 0 0 0.0823" size="0.038" mass="0.1879"/>
                  <site name="flange" pos="0 0 0.0823" size="0.005" group="4"/>
                  <!-- RG2-like gripper. Its z axis is the tool axis; jaws close along x. -->
                  <body name="gripper" pos="0 0 0.0823" childclass="gripper" gravcomp="1">
                    <geom name="gripper_housing" type="box" size="0.032 0.04 0.055" pos="0 0 0.065" mass="0.62"/>
                    <site name="tcp" pos="0 0 0.17" size="0.004" rgba="1 0 0 1" group="4"/>
                    <body name="finger_right" pos="0 0 0" gravcomp="1">
                      <joint name="finger_right" axis="1 0 0"/>
                      <geom name="finger_right" type="box" size="0.005 0.01375 0.03" pos="0.013 0 0.155" mass="0.03"/>
                      <geom name="pad_r1" class="pad" pos="0.004 -0.008 0.168"/>
                      <geom name="pad_r2" class="pad" pos="0.004 0.008 0.168"/>
                      <geom name="pad_r3" class="pad" pos="0.004 -0.008 0.18"/>
                      <geom name="pad_r4" class="pad" pos="0.004 0.008 0.18"/>
                    </body>
                    <body name="finger_left" pos="0 0 0" gravcomp="1">
                      <joint name="finger_left" axis="-1 0 0"/>
                      <geom name="finger_left" type="box" size="0.005 0.01375 0.03" pos="-0.013 0 0.155" mass="0.03"/>
                      <geom name="pad_l1" class="pad" pos="-0.004 -0.008 0.168"/>
                      <geom name="pad_l2" class="pad" pos="-0.004 0.008 0.168"/>
                      <geom name="pad_l3" class="pad" pos="-0.004 -0.008 0.18"/>
                      <geom name="pad_l4" class="pad" pos="-0.004 0.008 0.18"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- gainprm = kp; biasprm = (0, -kp, -kv). ctrl carries the velocity feed-forward. -->
    <general name="shoulder_pan" joint="shoulder_pan" biastype="affine" gainprm="4000" biasprm="0 -4000 -300"/>
    <general name="shoulder_lift" joint="shoulder_lift" biastype="affine" gainprm="4000" biasprm="0 -4000 -300"/>
    <general name="elbow" joint="elbow" biastype="affine" gainprm="3000" biasprm="0 -3000 -200"/>
    <general name="wrist_1" joint="wrist_1" biastype="affine" gainprm="600" biasprm="0 -600 -30"/>
    <general name="wrist_2" joint="wrist_2" biastype="affine" gainprm="600" biasprm="0 -600 -30"/>
    <general name="wrist_3" joint="wrist_3" biastype="affine" gainprm="400" biasprm="0 -400 -20"/>
    <!-- Jaw servo on the jaw opening (sum of both finger travels): a stiff position
         servo whose force limit is the grip force set point. A tendon force f pushes
         each finger with f, so the squeeze on a part equals the force limit. -->
    <general name="jaw" tendon="jaw" biastype="affine" gainprm="5000" biasprm="0 -5000 -60"
             ctrlrange="-0.06 0.11" forcelimited="true" forcerange="-40 40"/>
  </actuator>

  <tendon>
    <fixed name="jaw">
      <joint joint="finger_right" coef="1"/>
      <joint joint="finger_left" coef="1"/>
    </fixed>
    <!-- The RG2's linkage keeps both fingers symmetric; a stiff spring on their
         difference models it, so closing centres the part between the pads. -->
    <fixed name="jaw_sync" stiffness="10000" damping="60" springlength="0">
      <joint joint="finger_right" coef="1"/>
      <joint joint="finger_left" coef="-1"/>
    </fixed>
  </tendon>
</mujoco>
