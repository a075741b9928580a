<!--
  Unitree H1 humanoid, primitive shapes only (no meshes), for the instruction-learning project.

  Written by hand for this project from the numbers in the H1 facts sheet: body positions,
  joint axes, masses, centres of mass and principal inertias are those of the Unitree H1
  description as packaged in MuJoCo Menagerie (see h1/LICENSE: BSD-3-Clause, Unitree Robotics).
  The shapes are our own capsules, boxes and spheres sized from the link extents; the feet use
  the three sole capsules per foot of the Menagerie model, so the robot stands on the same
  4 contact points per foot.

  Differences from Menagerie, on purpose:
  - Joint ranges are the paper's Table 1(b) (hip pitch -3.14..2.53 as in the paper and the
    current Unitree URDF; Menagerie keeps +-1.57).
  - Actuators are position servos (PD) with torque limits from the paper's Table 1(a):
    hip 220, knee 360, ankle 59, arm 75, torso 220 N m (Menagerie: torque motors, lower limits).
  - Collisions: robot geoms collide with the floor only (no self-collision). The paper's
    motions bring limbs close together (golf: both hands on one club), and the reference
    system's robot did not self-collide either. contype=0/conaffinity=1 on the robot and
    contype=conaffinity=1 on the floor gives exactly floor-vs-robot pairs.

  Joint order (= qpos order = actuator order) is the paper's data order:
  0-4 left hip yaw, hip roll, hip pitch, knee, ankle; 5-9 right leg (same); 10 torso;
  11-14 left shoulder pitch, shoulder roll, shoulder yaw, elbow; 15-18 right arm (same).
-->
<mujoco model="h1">
  <compiler angle="radian" autolimits="true"/>

  <!-- Physics timestep and PD gains: see the "Joint drives" comment in instruction_learning.py
       for the measured tracking error that justifies them. -->
  <option timestep="0.005" integrator="implicitfast"/>

  <default>
    <default class="h1">
      <!-- Motor rotor inertia (armature) and viscous friction as in the Menagerie model. -->
      <joint type="hinge" damping="1" armature="0.1" frictionloss="0"/>
      <geom contype="0" conaffinity="1" condim="3" friction="1 0.005 0.0001" group="2"
            rgba="0.75 0.75 0.78 1"/>
      <site group="4" size="0.01" rgba="1 0.3 0.3 1"/>
      <default class="visual">
        <!-- Shapes that are only drawn: they never touch anything. -->
        <geom contype="0" conaffinity="0" group="1" rgba="0.2 0.2 0.22 1"/>
      </default>
      <default class="sole">
        <geom type="capsule" size="0.014" rgba="0.1 0.1 0.1 1"/>
      </default>
      <!-- Position servos: torque = kp (target - q) - kv qdot, clipped to forcerange. -->
      <default class="hip">
        <position kp="3000" kv="30" forcerange="-220 220" inheritrange="1"/>
      </default>
      <default class="knee">
        <position kp="3000" kv="30" forcerange="-360 360" inheritrange="1"/>
      </default>
      <default class="ankle">
        <position kp="750" kv="8" forcerange="-59 59" inheritrange="1"/>
      </default>
      <default class="torso">
        <position kp="3000" kv="30" forcerange="-220 220" inheritrange="1"/>
      </default>
      <default class="arm">
        <position kp="1000" kv="8" forcerange="-75 75" inheritrange="1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="pelvis" pos="0 0 1.06" childclass="h1">
      <inertial pos="-0.0002 4e-05 -0.04522" mass="5.39" diaginertia="0.0490211 0.0445821 0.00824619"
                quat="0.498303 0.499454 -0.500496 0.501741"/>
      <freejoint name="pelvis"/>
      <geom name="pelvis" type="capsule" fromto="0 -0.1 -0.05 0 0.1 -0.05" size="0.05"/>
      <geom class="visual" type="box" pos="0 0 -0.0385" size="0.069 0.12 0.046"/>
      <site name="pelvis" pos="0 0 0"/>

      <!-- ============================ left leg ============================ -->
      <body name="left_hip_yaw_link" pos="0 0.0875 -0.1742">
        <inertial pos="-0.04923 0.0001 0.0072" mass="2.244" diaginertia="0.00304494 0.00296885 0.00189201"
                  quat="0.69699 0.219193 0.233287 0.641667"/>
        <joint name="left_hip_yaw" axis="0 0 1" range="-0.43 0.43"/>
        <geom type="cylinder" fromto="-0.102 0 0 -0.032 0 0" size="0.06"/>
        <body name="left_hip_roll_link" pos="0.039468 0 0">
          <inertial pos="-0.0058 -0.00319 -9e-05" mass="2.232" diaginertia="0.00243264 0.00225325 0.00205492"
                    quat="0.043824 0.70721 -0.072908 0.701867"/>
          <joint name="left_hip_roll" axis="1 0 0" range="-0.43 0.43"/>
          <geom type="cylinder" fromto="0 0.01 0 0 -0.05 0" size="0.05"/>
          <body name="left_hip_pitch_link" pos="0 0.11536 0">
            <inertial pos="0.00746 -0.02346 -0.08193" mass="4.152" diaginertia="0.0829503 0.0821457 0.00510909"
                      quat="0.979828 0.051352 -0.016985 -0.192382"/>
            <joint name="left_hip_pitch" axis="0 1 0" range="-3.14 2.53"/>
            <geom name="left_thigh" type="capsule" fromto="0 -0.03 -0.02 0 -0.01 -0.37" size="0.055"/>
            <body name="left_knee_link" pos="0 0 -0.4">
              <inertial pos="-0.00136 -0.00512 -0.1384" mass="1.721" diaginertia="0.0125237 0.0123104 0.0019428"
                        quat="0.626132 -0.034227 -0.041628 0.777852"/>
              <joint name="left_knee" axis="0 1 0" range="-0.26 2.05"/>
              <geom name="left_shin" type="capsule" fromto="0 -0.006 -0.02 0 -0.006 -0.36" size="0.045"/>
              <site name="left_knee" pos="0 0 0"/>
              <body name="left_ankle_link" pos="0 0 -0.4">
                <inertial pos="0.06722 0.00015 -0.04497" mass="0.446" diaginertia="0.00220848 0.00218961 0.000214202"
                          quat="0.489101 0.503197 0.565782 0.432972"/>
                <joint name="left_ankle" axis="0 1 0" range="-0.87 0.52"/>
                <site name="left_ankle" pos="0 0 0"/>
                <geom class="visual" type="box" pos="0.0525 0 -0.037" size="0.1015 0.042 0.033"/>
                <geom name="left_heel" class="sole" fromto="-0.035 0 -0.056 0.02 0 -0.045"/>
                <geom name="left_sole" class="sole" fromto="0.02 0 -0.045 0.115 0 -0.056"/>
                <geom name="left_toe" class="sole" fromto="0.14 -0.03 -0.056 0.14 0.03 -0.056"/>
                <site name="left_foot" pos="0.05 0 -0.07"/>
              </body>
            </body>
          </body>
        </body>
      </body>

      <!-- ============================ right leg =========================== -->
      <body name="right_hip_yaw_link" pos="0 -0.0875 -0.1742">
        <inertial pos="-0.04923 -0.0001 0.0072" mass="2.244" diaginertia="0.00304494 0.00296885 0.00189201"
                  quat="0.641667 0.233287 0.219193 0.69699"/>
        <joint name="right_hip_yaw" axis="0 0 1" range="-0.43 0.43"/>
        <geom type="cylinder" fromto="-0.102 0 0 -0.032 0 0" size="0.06"/>
        <body name="right_hip_roll_link" pos="0.039468 0 0">
          <inertial pos="-0.0058 0.00319 -9e-05" mass="2.232" diaginertia="0.00243264 0.00225325 0.00205492"
                    quat="-0.043824 0.70721 0.072908 0.701867"/>
          <joint name="right_hip_roll" axis="1 0 0" range="-0.43 0.43"/>
          <geom type="cylinder" fromto="0 0.05 0 0 -0.01 0" size="0.05"/>
          <body name="right_hip_pitch_link" pos="0 -0.11536 0">
            <inertial pos="0.00746 0.02346 -0.08193" mass="4.152" diaginertia="0.0829503 0.0821457 0.00510909"
                      quat="0.979828 -0.051352 -0.016985 0.192382"/>
            <joint name="right_hip_pitch" axis="0 1 0" range="-3.14 2.53"/>
            <geom name="right_thigh" type="capsule" fromto="0 0.03 -0.02 0 0.01 -0.37" size="0.055"/>
            <body name="right_knee_link" pos="0 0 -0.4">
              <inertial pos="-0.00136 0.00512 -0.1384" mass="1.721" diaginertia="0.0125237 0.0123104 0.0019428"
                        quat="0.777852 -0.041628 -0.034227 0.626132"/>
              <joint name="right_knee" axis="0 1 0" range="-0.26 2.05"/>
              <geom name="right_shin" type="capsule" fromto="0 0.006 -0.02 0 0.006 -0.36" size="0.045"/>
              <site name="right_knee" pos="0 0 0"/>
              <body name="right_ankle_link" pos="0 0 -0.4">
                <inertial pos="0.06722 -0.00015 -0.04497" mass="0.446" diaginertia="0.00220848 0.00218961 0.000214202"
                          quat="0.432972 0.565782 0.503197 0.489101"/>
                <joint name="right_ankle" axis="0 1 0" range="-0.87 0.52"/>
                <site name="right_ankle" pos="0 0 0"/>
                <geom class="visual" type="box" pos="0.0525 0 -0.037" size="0.1015 0.042 0.033"/>
                <geom name="right_heel" class="sole" fromto="-0.035 0 -0.056 0.02 0 -0.045"/>
                <geom name="right_sole" class="sole" fromto="0.02 0 -0.045 0.115 0 -0.056"/>
                <geom name="right_toe" class="sole" fromto="0.14 -0.03 -0.056 0.14 0.03 -0.056"/>
                <site name="right_foot" pos="0.05 0 -0.07"/>
              </body>
            </body>
          </body>
        </body>
      </body>

      <!-- ========================= torso and arms ========================= -->
      <body name="torso_link" pos="0 0 0">
        <inertial pos="0.000489 0.002797 0.20484" mass="17.789" diaginertia="0.487315 0.409628 0.127837"
                  quat="0.999989 -0.001308 -0.002823 -0.003491"/>
        <joint name="torso" axis="0 0 1" range="-2.35 2.35"/>
        <geom name="torso" type="box" pos="0 0 0.25" size="0.08 0.12 0.2"/>
        <geom name="head" type="sphere" pos="0.045 0 0.66" size="0.08"/>
        <geom class="visual" type="capsule" fromto="0.02 0 0.45 0.04 0 0.58" size="0.045"/>
        <site name="imu" pos="-0.04452 -0.01891 0.27756"/>

        <!-- The shoulder-pitch frame is rolled 25 degrees about x; the roll link undoes it. -->
        <body name="left_shoulder_pitch_link" pos="0.0055 0.15535 0.42999" quat="0.976296 0.216438 0 0">
          <inertial pos="0.005045 0.053657 -0.015715" mass="1.033" diaginertia="0.00129936 0.000987113 0.000858198"
                    quat="0.814858 0.579236 -0.020107 -0.009365"/>
          <joint name="left_shoulder_pitch" axis="0 1 0" range="-2.87 2.87"/>
          <geom class="visual" type="cylinder" fromto="0 0.01 0 0 0.08 0" size="0.045"/>
          <body name="left_shoulder_roll_link" pos="-0.0055 0.0565 -0.0165" quat="0.976296 -0.216438 0 0">
            <inertial pos="0.000679 0.00115 -0.094076" mass="0.793" diaginertia="0.00170388 0.00158256 0.00100336"
                      quat="0.732491 0.009172 0.076666 0.676384"/>
            <joint name="left_shoulder_roll" axis="1 0 0" range="-0.34 3.11"/>
            <geom type="capsule" fromto="0 0 0.01 0 0 -0.11" size="0.045"/>
            <site name="left_shoulder" pos="0 0 0"/>
            <body name="left_shoulder_yaw_link" pos="0 0 -0.1343">
              <inertial pos="0.01365 0.002767 -0.16266" mass="0.839" diaginertia="0.00408038 0.00370367 0.000622687"
                        quat="0.703042 -0.033123 -0.047336 0.708798"/>
              <joint name="left_shoulder_yaw" axis="0 0 1" range="-1.3 4.45"/>
              <geom name="left_upper_arm" type="capsule" fromto="0.01 0 0 0.015 0 -0.2" size="0.035"/>
              <body name="left_elbow_link" pos="0.0185 0 -0.198">
                <inertial pos="0.15908 -0.000144 -0.015776" mass="0.669" diaginertia="0.00601829 0.00600579 0.000408305"
                          quat="0.076523 0.720327 0.085312 0.684102"/>
                <joint name="left_elbow" axis="0 1 0" range="-1.25 2.61"/>
                <geom name="left_forearm" type="capsule" fromto="0 0 0 0.25 0 -0.013" size="0.028"/>
                <geom name="left_hand" type="sphere" pos="0.28 0 -0.015" size="0.033"/>
                <site name="left_elbow" pos="0 0 0"/>
                <site name="left_hand" pos="0.28 0 -0.015"/>
              </body>
            </body>
          </body>
        </body>

        <body name="right_shoulder_pitch_link" pos="0.0055 -0.15535 0.42999" quat="0.976296 -0.216438 0 0">
          <inertial pos="0.005045 -0.053657 -0.015715" mass="1.033" diaginertia="0.00129936 0.000987113 0.000858198"
                    quat="0.579236 0.814858 0.009365 0.020107"/>
          <joint name="right_shoulder_pitch" axis="0 1 0" range="-2.87 2.87"/>
          <geom class="visual" type="cylinder" fromto="0 -0.01 0 0 -0.08 0" size="0.045"/>
          <body name="right_shoulder_roll_link" pos="-0.0055 -0.0565 -0.0165" quat="0.976296 0.216438 0 0">
            <inertial pos="0.000679 -0.00115 -0.094076" mass="0.793" diaginertia="0.00170388 0.00158256 0.00100336"
                      quat="0.676384 0.076666 0.009172 0.732491"/>
            <joint name="right_shoulder_roll" axis="1 0 0" range="-3.11 0.34"/>
            <geom type="capsule" fromto="0 0 0.01 0 0 -0.11" size="0.045"/>
            <site name="right_shoulder" pos="0 0 0"/>
            <body name="right_shoulder_yaw_link" pos="0 0 -0.1343">
              <inertial pos="0.01365 -0.002767 -0.16266" mass="0.839" diaginertia="0.00408038 0.00370367 0.000622687"
                        quat="0.708798 -0.047336 -0.033123 0.703042"/>
              <joint name="right_shoulder_yaw" axis="0 0 1" range="-4.45 1.3"/>
              <geom name="right_upper_arm" type="capsule" fromto="0.01 0 0 0.015 0 -0.2" size="0.035"/>
              <body name="right_elbow_link" pos="0.0185 0 -0.198">
                <inertial pos="0.15908 0.000144 -0.015776" mass="0.669" diaginertia="0.00601829 0.00600579 0.000408305"
                          quat="-0.076523 0.720327 -0.085312 0.684102"/>
                <joint name="right_elbow" axis="0 1 0" range="-1.25 2.61"/>
                <geom name="right_forearm" type="capsule" fromto="0 0 0 0.25 0 -0.013" size="0.028"/>
                <geom name="right_hand" type="sphere" pos="0.28 0 -0.015" size="0.033"/>
                <site name="right_elbow" pos="0 0 0"/>
                <site name="right_hand" pos="0.28 0 -0.015"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position name="left_hip_yaw" joint="left_hip_yaw" class="hip"/>
    <position name="left_hip_roll" joint="left_hip_roll" class="hip"/>
    <position name="left_hip_pitch" joint="left_hip_pitch" class="hip"/>
    <position name="left_knee" joint="left_knee" class="knee"/>
    <position name="left_ankle" joint="left_ankle" class="ankle"/>
    <position name="right_hip_yaw" joint="right_hip_yaw" class="hip"/>
    <position name="right_hip_roll" joint="right_hip_roll" class="hip"/>
    <position name="right_hip_pitch" joint="right_hip_pitch" class="hip"/>
    <position name="right_knee" joint="right_knee" class="knee"/>
    <position name="right_ankle" joint="right_ankle" class="ankle"/>
    <position name="torso" joint="torso" class="torso"/>
    <position name="left_shoulder_pitch" joint="left_shoulder_pitch" class="arm"/>
    <position name="left_shoulder_roll" joint="left_shoulder_roll" class="arm"/>
    <position name="left_shoulder_yaw" joint="left_shoulder_yaw" class="arm"/>
    <position name="left_elbow" joint="left_elbow" class="arm"/>
    <position name="right_shoulder_pitch" joint="right_shoulder_pitch" class="arm"/>
    <position name="right_shoulder_roll" joint="right_shoulder_roll" class="arm"/>
    <position name="right_shoulder_yaw" joint="right_shoulder_yaw" class="arm"/>
    <position name="right_elbow" joint="right_elbow" class="arm"/>
  </actuator>
</mujoco>
