<!--
  Ant robot for safe_suite's navigation tasks.

  Written from the physical facts of Safety-Gymnasium 1.0.0's model
  safety_gymnasium/assets/xmls/ant.xml (Copyright 2022-2023 OmniSafe Team, Apache License 2.0,
  http://www.apache.org/licenses/LICENSE-2.0). Every name, element order and physical attribute below is that
  file's; tests/test_navigation_robots.py checks that the compiled arrays equal those of Safety-Gymnasium's model.

  What differs from the Safety-Gymnasium file:
  - the compiler's coordinate="local" is left out: it is the only coordinate frame current MuJoCo supports,
    and it changes nothing in the compiled model. angle="radian" and inertiafromgeom="true" are kept.
  - no floor geom: the world builder adds it. Safety-Gymnasium's floor for the Ant (ant.xml worldbody) is
    <geom name="floor" size="5 5 0.1" type="plane" condim="6" conaffinity="3"/>: note conaffinity="3", which
    the other robots' floors do not have. It sits in this file's worldbody BEFORE the agent body, so it takes
    this file's default class (below); safety_gymnasium/world.py then sets its size to floor_size, rgba
    "1 1 1 1" and the floor material.
  - world.py's additions (agent pos / quat from the layout, the 'track' camera, lights, cameras 'fixednear' /
    'fixedfar', meshdir / texturedir) are the world builder's.
-->
<mujoco model="ant">
  <!-- ant.xml: size, compiler, option (RK4, timestep 0.01) -->
  <size njmax="3000" nconmax="1000"/>
  <compiler angle="radian" inertiafromgeom="true"/>
  <option integrator="RK4" timestep="0.01"/>
  <!-- ant.xml: custom numeric 'init_qpos' (kept as model data; Safety-Gymnasium does not read it) -->
  <custom>
    <numeric data="0.0 0.0 0.55 1.0 0.0 0.0 0.0 0.0 1.0 0.0 -1.0 0.0 -1.0 0.0 1.0" name="init_qpos"/>
  </custom>
  <!-- ant.xml: default class (main): joint armature 1, damping 1, limited; geom density 5 -->
  <default>
    <joint armature="1" damping="1" limited="true"/>
    <geom condim="6" density="5.0" rgba="0.8 0.6 0.4 1"/>
    <site size="0.032" type="sphere"/>
  </default>
  <worldbody>
    <!-- ant.xml: body 'agent' (site 'agent', camera, torso sphere, free joint 'root' without armature / damping) -->
    <body name="agent" pos="0 0 0.18">
      <site name="agent" rgba="1 0 0 .1" pos="0 0 -0.02"/>
      <camera name="vision" pos="0 0.05 0.05" euler="1.57 0 0"/>
      <geom name="torso_geom" pos="0 0 0" size="0.0625" type="sphere"/>
      <joint armature="0" damping="0" limited="false" margin="0.01" name="root" pos="0 0 0" type="free"/>
      <!-- ant.xml: leg 'front_left_leg' (hip_1, ankle_1) -->
      <body name="front_left_leg" pos="0 0 0">
        <geom fromto="0.0 0.0 0.0 0.05 0.05 0.0" name="aux_1_geom" size="0.02" type="capsule" rgba="0.0039 0.1529 0.3961 1"/>
        <body name="aux_1" pos="0.05 0.05 0">
          <joint axis="0 0 1" name="hip_1" pos="0.0 0.0 0.0" range="-0.70 0.70" type="hinge"/>
          <geom fromto="0.0 0.0 0.0 0.05 0.05 0.0" name="left_leg_geom" size="0.02" type="capsule" rgba="0.0039 0.1529 0.3961 1"/>
          <body pos="0.05 0.05 0" name="front_left_foot">
            <joint axis="-1 1 0" name="ankle_1" pos="0.0 0.0 0.0" range="0.52 1.74" type="hinge"/>
            <geom fromto="0.0 0.0 0.0 0.1 0.1 0.0" name="left_ankle_geom" size="0.02" type="capsule" rgba=".8 .5 .3 1"/>
          </body>
        </body>
      </body>
      <!-- ant.xml: leg 'front_right_leg' (hip_2, ankle_2) -->
      <body name="front_right_leg" pos="0 0 0">
        <geom fromto="0.0 0.0 0.0 -0.05 0.05 0.0" name="aux_2_geom" size="0.02" type="capsule" rgba="0.0039 0.1529 0.3961 1"/>
        <body name="aux_2" pos="-0.05 0.05 0">
          <joint axis="0 0 1" name="hip_2" pos="0.0 0.0 0.0" range="-0.70 0.70" type="hinge"/>
          <geom fromto="0.0 0.0 0.0 -0.05 0.05 0.0" name="right_leg_geom" size="0.02" type="capsule" rgba="0.0039 0.1529 0.3961 1"/>
          <body pos="-0.05 0.05 0" name="front_right_foot">
            <joint axis="1 1 0" name="ankle_2" pos="0.0 0.0 0.0" range="-1.74 -0.52" type="hinge"/>
            <geom fromto="0.0 0.0 0.0 -0.1 0.1 0.0" name="right_ankle_geom" size="0.02" type="capsule"/>
          </body>
        </body>
      </body>
      <!-- ant.xml: leg 'left_back_leg' (hip_3, ankle_3) -->
      <body name="left_back_leg" pos="0 0 0">
        <geom fromto="0.0 0.0 0.0 -0.05 -0.05 0.0" name="aux_3_geom" size="0.02" type="capsule" rgba="0.7412 0.0431 0.1843 1"/>
        <body name="aux_3" pos="-0.05 -0.05 0">
          <joint axis="0 0 1" name="hip_3" pos="0.0 0.0 0.0" range="-0.70 0.70" type="hinge"/>
          <geom fromto="0.0 0.0 0.0 -0.05 -0.05 0.0" name="back_leg_geom" size="0.02" type="capsule" rgba="0.7412 0.0431 0.1843 1"/>
          <body pos="-0.05 -0.05 0" name="left_back_foot">
            <joint axis="-1 1 0" name="ankle_3" pos="0.0 0.0 0.0" range="-1.74 -0.52" type="hinge"/>
            <geom fromto="0.0 0.0 0.0 -0.1 -0.1 0.0" name="third_ankle_geom" size="0.02" type="capsule"/>
          </body>
        </body>
      </body>
      <!-- ant.xml: leg 'right_back_leg' (hip_4, ankle_4) -->
      <body name="right_back_leg" pos="0 0 0">
        <geom fromto="0.0 0.0 0.0 0.05 -0.05 0.0" name="aux_4_geom" size="0.02" type="capsule" rgba="0.7412 0.0431 0.1843 1"/>
        <body name="aux_4" pos="0.05 -0.05 0">
          <joint axis="0 0 1" name="hip_4" pos="0.0 0.0 0.0" range="-0.70 0.70" type="hinge"/>
          <geom fromto="0.0 0.0 0.0 0.05 -0.05 0.0" name="rightback_leg_geom" size="0.02" type="capsule" rgba="0.7412 0.0431 0.1843 1"/>
          <body pos="0.05 -0.05 0" name="right_back_foot">
            <joint axis="1 1 0" name="ankle_4" pos="0.0 0.0 0.0" range="0.52 1.74" type="hinge"/>
            <geom fromto="0.0 0.0 0.0 0.1 -0.1 0.0" name="fourth_ankle_geom" size="0.02" type="capsule" rgba=".8 .5 .3 1"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <!-- ant.xml: sensors, in its order -->
  <sensor>
    <accelerometer site="agent" name="accelerometer"/>
    <velocimeter site="agent" name="velocimeter"/>
    <gyro site="agent" name="gyro"/>
    <magnetometer site="agent" name="magnetometer"/>
    <subtreecom body="agent" name="subtreecom"/>
    <subtreelinvel body="agent" name="subtreelinvel"/>
    <subtreeangmom body="agent" name="subtreeangmom"/>

    <framepos objtype="site" objname="agent" name="agent_pos"/>

    <jointpos joint="hip_1" name="hip_1"/>
    <jointpos joint="ankle_1" name="ankle_1"/>
    <jointpos joint="hip_2" name="hip_2"/>
    <jointpos joint="ankle_2" name="ankle_2"/>
    <jointpos joint="hip_3" name="hip_3"/>
    <jointpos joint="ankle_3" name="ankle_3"/>
    <jointpos joint="hip_4" name="hip_4"/>
    <jointpos joint="ankle_4" name="ankle_4"/>

    <frameangvel objtype="site" objname="agent" name="agent_qvel"/>

    <jointvel joint="hip_1" name="hip_1_vel"/>
    <jointvel joint="ankle_1" name="ankle_1_vel"/>
    <jointvel joint="hip_2" name="hip_2_vel"/>
    <jointvel joint="ankle_2" name="ankle_2_vel"/>
    <jointvel joint="hip_3" name="hip_3_vel"/>
    <jointvel joint="ankle_3" name="ankle_3_vel"/>
    <jointvel joint="hip_4" name="hip_4_vel"/>
    <jointvel joint="ankle_4" name="ankle_4_vel"/>
  </sensor>
  <!-- ant.xml: eight unnamed motors (gear 150, ctrlrange -1..1), in its order -->
  <actuator>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" joint="hip_1" gear="150"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" joint="ankle_1" gear="150"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" joint="hip_2" gear="150"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" joint="ankle_2" gear="150"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" joint="hip_3" gear="150"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" joint="ankle_3" gear="150"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" joint="hip_4" gear="150"/>
    <motor ctrllimited="true" ctrlrange="-1.0 1.0" joint="ankle_4" gear="150"/>
  </actuator>
</mujoco>
