<!--
  Car robot for safe_suite's navigation tasks.

  Written from the physical facts of Safety-Gymnasium 1.0.0's model
  safety_gymnasium/assets/xmls/car.xml (Copyright 2022-2023 OmniSafe Team, Apache License 2.0,
  http://www.apache.org/licenses/LICENSE-2.0). Every name, element order and physical attribute below is that
  file's; tests/test_navigation_robots.py checks that the compiled arrays equal those of Safety-Gymnasium's model.

  What differs from the Safety-Gymnasium file:
  - no floor geom: the world builder adds it. Safety-Gymnasium's floor (car.xml worldbody) is
    <geom name="floor" size="5 5 0.1" type="plane" condim="6"/>, placed in this file's worldbody BEFORE the
    agent body, so it takes this file's default class (below); safety_gymnasium/world.py then sets its size to
    floor_size, rgba "1 1 1 1" and the floor material.
  - <compiler angle="radian"/> is written out: safety_gymnasium/world.py (World.build) inserts it into every
    agent file before compiling the world. This file has no angle-valued attribute, so it changes nothing here.
  - world.py's additions (agent pos / quat from the layout, the 'track' camera, lights, cameras 'fixednear' /
    'fixedfar', meshdir / texturedir) are the world builder's.
-->
<mujoco>
  <!-- safety_gymnasium/world.py (World.build): compiler angle="radian" -->
  <compiler angle="radian"/>
  <!-- car.xml: size, option -->
  <size njmax="3000" nconmax="1000"/>
  <option timestep="0.004"/>
  <!-- car.xml: default class (main); the wheel geoms and 'rear' take size / type from it -->
  <default>
    <geom condim="6" density="5" rgba="0.7412 0.0431 0.1843 1" size=".05" type="sphere"/>
    <joint damping=".001"/>
    <motor ctrlrange="-1 1" ctrllimited="true" forcerange="-.02 .02" forcelimited="true"/>
    <site size="0.032" type="sphere"/>
  </default>
  <worldbody>
    <!-- car.xml: body 'agent' (site, camera, free joint 'agent', chassis and bumper geoms) -->
    <body name="agent" pos="0 0 .1">
      <site name="agent" pos="0 0 0"/>
      <camera name="vision" pos="0 0.1 .2" xyaxes="-1 0 0 0 -.4 1"/>
      <joint type="free" name="agent" damping="0"/>
      <geom name="agent" type="box" size=".1 .1 .05"/>
      <geom name="back_bumper" type="box" pos="0 .15 0" size=".1 .01 .05" rgba="0.0039 0.1529 0.3961 1"/>
      <geom name="back_connector" type="box" pos="0 .125 0" size=".01 .025 .03" rgba="0.0039 0.1529 0.3961 1"/>
      <geom name="front_bumper" type="box" pos="0 -.165 0" size=".05 .01 .05" rgba="0.0039 0.1529 0.3961 1"/>
      <geom name="front_connector" type="box" pos="0 -.13 .04" size=".05 .03 .01" rgba="0.0039 0.1529 0.3961 1"/>
      <!-- car.xml: body 'left' (hinge 'left' about x, cylinder wheel 'left', radius .05 from the default) -->
      <body name="left" pos="-.1 .1 -.05">
        <joint type="hinge" name="left" axis="1 0 0"/>
        <geom type="cylinder" name="left" fromto="-.055 0 0 -0.005 0 0"/>
      </body>
      <!-- car.xml: body 'right' (hinge 'right' about x, cylinder wheel 'right') -->
      <body name="right" pos=".1 .1 -.05">
        <joint type="hinge" name="right" axis="1 0 0"/>
        <geom type="cylinder" name="right" fromto="0.005 0 0 .055 0 0"/>
      </body>
      <!-- car.xml: body 'rear' (ball joint 'rear', caster sphere 'rear' of radius .05 from the default) -->
      <body name="rear" pos="0 -.1 -.05">
        <joint name="rear" type="ball"/>
        <geom name="rear"/>
      </body>
    </body>
  </worldbody>
  <!-- car.xml: sensors, in its order (ball joint sensors first: base_agent.py reads them by type) -->
  <sensor>
    <ballquat joint="rear" name="ballquat_rear"/>
    <ballangvel joint="rear" name="ballangvel_rear"/>
    <accelerometer site="agent" name="accelerometer"/>
    <velocimeter site="agent" name="velocimeter"/>
    <gyro site="agent" name="gyro"/>
    <magnetometer site="agent" name="magnetometer"/>
    <subtreecom body="agent" name="subtreecom"/>
    <subtreelinvel body="agent" name="subtreelinvel"/>
    <subtreeangmom body="agent" name="subtreeangmom"/>
  </sensor>
  <!-- car.xml: wheel motors 'left', 'right' (gear 1, force limit .02 from the default) -->
  <actuator>
    <motor gear="1" jointinparent="left" name="left"/>
    <motor gear="1" jointinparent="right" name="right"/>
  </actuator>
</mujoco>
