<!-- H1 on a flat floor with a light: the scene the environment simulates. -->
<mujoco model="h1 scene">
  <include file="h1.xml"/>

  <statistic center="0 0 0.9" extent="1.8"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="150" elevation="-15" offwidth="640" offheight="480"/>
  </visual>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="512" height="3072"/>
    <texture type="2d" name="groundplane" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4"
             rgb2="0.1 0.2 0.3" markrgb="0.8 0.8 0.8" width="300" height="300"/>
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="5 5" reflectance="0.2"/>
  </asset>

  <worldbody>
    <light pos="0 0 3.5" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="groundplane" contype="1" conaffinity="1"/>
    <!-- An invisible anchor the pelvis can be welded to: the environment moves it to the reference
         pelvis pose and switches the weld on during the feedforward-switching window (paper
         Sec. 2.3), the way the reference system held its root fixed for the first steps. -->
    <body name="pelvis_anchor" mocap="true" pos="0 0 0.98"/>
  </worldbody>

  <equality>
    <weld name="hold_pelvis" body1="pelvis" body2="pelvis_anchor" relpose="0 0 0 1 0 0 0" active="false" solref="0.01 1"/>
  </equality>

  <!-- Standing: knees bent (hip pitch -0.4, knee 0.8, ankle -0.4) with the soles flat on the floor. -->
  <keyframe>
    <key name="stand"
         qpos="0 0 0.98 1 0 0 0
               0 0 -0.4 0.8 -0.4  0 0 -0.4 0.8 -0.4  0  0 0 0 0  0 0 0 0"
         ctrl="0 0 -0.4 0.8 -0.4  0 0 -0.4 0.8 -0.4  0  0 0 0 0  0 0 0 0"/>
  </keyframe>
</mujoco>
