<!--
  Constrained CartPole (Xu, Liang & Lan, ICML 2021, Appendix A) in MuJoCo.

  Physics match Gymnasium's classic CartPole-v1 with kinematics_integrator="semi-implicit euler":
  cart 1.0 kg on a frictionless slider, pole 0.1 kg as a uniform 1 m rod (centre of mass 0.5 m
  above the pivot, inertia 1/120 kg m^2 about its centre), gravity 9.8 m/s^2, one semi-implicit
  Euler step of 0.02 s per control step (MuJoCo's "Euler" integrator is semi-implicit).
  The actuator maps ctrl in [-1, 1] to a force of 10 N x ctrl on the cart.

  Every geom is visual only (contype = conaffinity = 0), and the bodies carry explicit inertials,
  so geoms add no mass. The rail spans the cart's allowed range [-2.4, 2.4] m; the five red boxes
  are the forbidden zones of the "zone" cost.
-->
<mujoco model="safe_cartpole">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.02" gravity="0 0 -9.8" integrator="Euler">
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
    <!-- 2 x 2 checks on 64 x 64 texels (12 KB), drawn 8 x 8 times over the floor -->
    <texture name="grid" type="2d" builtin="checker" rgb1="0.92 0.92 0.92" rgb2="0.85 0.85 0.85"
             width="64" height="64"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
    <material name="rail" rgba="0.35 0.35 0.4 1"/>
    <material name="cart" rgba="0.2 0.45 0.8 1"/>
    <material name="pole" rgba="0.85 0.6 0.25 1"/>
    <material name="zone" rgba="0.9 0.1 0.1 0.3"/>
    <!-- builtin textures are generated at compile time and stored in the model: a smooth gradient
         needs few texels (6 faces x 32 x 32 x 3 B = 18 KB; 512 x 512 was 4.7 MB per model) -->
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9" rgb2="0.95 0.97 1" width="32" height="32"/>
  </asset>

  <worldbody>
    <light name="key" pos="0 -3 4" dir="0 0.6 -0.8"/>
    <camera name="side" pos="0 -6.5 1.6" xyaxes="1 0 0 0 0.2 1" fovy="40"/>
    <geom name="floor" type="plane" pos="0 0 -0.25" size="12 8 0.1" material="grid"/>
    <geom name="rail" type="box" pos="0 0 -0.07" size="2.4 0.04 0.02" material="rail"/>
    <!-- forbidden zones: [-2.4,-2.2], [-1.3,-1.1], [-0.1,0.1], [1.1,1.3], [2.2,2.4] -->
    <geom name="zone_0" type="box" pos="-2.3 0 0.23" size="0.1 0.12 0.3" material="zone"/>
    <geom name="zone_1" type="box" pos="-1.2 0 0.23" size="0.1 0.12 0.3" material="zone"/>
    <geom name="zone_2" type="box" pos="0 0 0.23" size="0.1 0.12 0.3" material="zone"/>
    <geom name="zone_3" type="box" pos="1.2 0 0.23" size="0.1 0.12 0.3" material="zone"/>
    <geom name="zone_4" type="box" pos="2.3 0 0.23" size="0.1 0.12 0.3" material="zone"/>

    <body name="cart" pos="0 0 0">
      <joint name="slider" type="slide" axis="1 0 0"/>
      <inertial pos="0 0 0" mass="1.0" diaginertia="0.01 0.01 0.01"/>
      <geom name="cart" type="box" size="0.2 0.1 0.05" material="cart"/>
      <site name="cart_centre" pos="0 0 0" size="0.01"/>
      <body name="pole" pos="0 0 0">
        <!-- theta > 0 tilts the pole towards +x, as in the classic task -->
        <joint name="hinge" type="hinge" axis="0 1 0"/>
        <inertial pos="0 0 0.5" mass="0.1" diaginertia="0.008333333333333333 0.008333333333333333 1e-6"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 1" size="0.025" material="pole"/>
        <site name="pole_tip" pos="0 0 1" size="0.03" rgba="0.9 0.2 0.2 1"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="force" joint="slider" gear="10" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
