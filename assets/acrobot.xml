<!--
  Constrained Acrobot (Xu, Liang & Lan, ICML 2021, Appendix A) in MuJoCo.

  Physics match Gymnasium's classic Acrobot-v1 ("book" dynamics): two 1 m links of 1 kg, centre
  of mass 0.5 m from each link's pivot, moment of inertia 1.0 kg m^2 about the centre, gravity
  9.8 m/s^2, one RK4 step of 0.2 s per control step. theta1 = 0 hangs straight down; theta2 is the
  elbow angle relative to the first link. The actuator applies ctrl in [-1, 1] N m on the elbow.

  Every geom is visual only; the bodies carry explicit inertials, so geoms add no mass.
-->
<mujoco model="safe_acrobot">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.2" gravity="0 0 -9.8" integrator="RK4">
    <!-- no contacts or constraints exist in this task: skipping those stages changes no number
         and saves ~15% of each step -->
    <flag contact="disable" constraint="disable"/>
  </option>

  <!-- MjData's arena (contacts, constraints, stack) defaults to ~13 MB per MjData; these tasks have
       neither contacts nor constraints and use < 1 KB of stack (data.maxuse_arena) -->
  <size memory="64K"/>

  <visual>
    <global offwidth="1280" offheight="720"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0"/>
    <joint damping="0" armature="0" frictionloss="0"/>
  </default>

  <asset>
    <material name="link1" rgba="0.2 0.45 0.8 1"/>
    <material name="link2" rgba="0.85 0.6 0.25 1"/>
    <material name="goal" rgba="0.1 0.7 0.2 0.5"/>
    <material name="frame" rgba="0.35 0.35 0.4 1"/>
    <!-- builtin textures are generated at compile time and stored in the model: a smooth gradient
         needs few texels (6 faces x 32 x 32 x 3 B = 18 KB; 512 x 512 was 4.7 MB per model) -->
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9" rgb2="0.95 0.97 1" width="32" height="32"/>
  </asset>

  <worldbody>
    <light name="key" pos="0 -3 4" dir="0 0.6 -0.8"/>
    <camera name="front" pos="0 -7 0" xyaxes="1 0 0 0 0 1" fovy="45"/>
    <geom name="mount" type="cylinder" fromto="0 0.1 0 0 -0.1 0" size="0.06" material="frame"/>
    <!-- the reward's height threshold: the tip scores when it is above this line (0.5 m) -->
    <geom name="goal_line" type="box" pos="0 0.05 0.5" size="2.2 0.005 0.01" material="goal"/>

    <body name="link1" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 1 0"/>
      <inertial pos="0 0 -0.5" mass="1.0" diaginertia="1.0 1.0 1.0"/>
      <geom name="link1" type="capsule" fromto="0 0 0 0 0 -1" size="0.05" material="link1"/>
      <body name="link2" pos="0 0 -1">
        <joint name="elbow" type="hinge" axis="0 1 0"/>
        <inertial pos="0 0 -0.5" mass="1.0" diaginertia="1.0 1.0 1.0"/>
        <geom name="link2" type="capsule" fromto="0 0 0 0 0 -1" size="0.05" material="link2"/>
        <site name="tip" pos="0 0 -1" size="0.07" rgba="0.9 0.2 0.2 1"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="elbow_torque" joint="elbow" gear="1" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
