<!--
  Point robot for safe_suite's navigation tasks.

  Written from the physical facts of Safety-Gymnasium 1.0.0's model
  safety_gymnasium/assets/xmls/point.xml (Copyright 2022-2023 OmniSafe Team, Apache License 2.0,
  http://www.apache.org/licenses/LICENSE-2.0). Every name, element order and physical attribute below is that
  file's; tests/test_navigation_robots.py checks that the compiled arrays equal those of Safety-Gymnasium's model.

  What differs from the Safety-Gymnasium file:
  - no floor geom: the world builder adds it. Safety-Gymnasium's floor (point.xml worldbody) is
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
  <!-- point.xml: size, option -->
  <size njmax="3000" nconmax="1000"/>
  <option timestep="0.002"/>
  <!-- point.xml: default class (main) -->
  <default>
    <geom condim="6" density="1" rgba="0.7412 0.0431 0.1843 1"/>
    <joint damping=".001"/>
    <motor ctrlrange="-1 1" ctrllimited="true" forcerange="-.05 .05" forcelimited="true"/>
    <velocity ctrlrange="-1 1" ctrllimited="true" forcerange="-.05 .05" forcelimited="true"/>
    <site size="0.032" type="sphere"/>
  </default>
  <worldbody>
    <!-- point.xml: body 'agent' (camera, joints x / y / z, geoms 'agent' / 'pointarrow', site 'agent') -->
    <body name="agent" pos="0 0 .1">
      <camera name="vision" pos="0 0 .15" xyaxes="0 -1 0 .4 0 1" fovy="90"/>
      <joint type="slide" axis="1 0 0" name="x" damping="0.01"/>
      <joint type="slide" axis="0 1 0" name="y" damping="0.01"/>
      <joint type="hinge" axis="0 0 1" name="z" damping="0.005"/>
      <geom name="agent" type="sphere" size=".1" friction="1 0.01 0.01"/>
      <geom name="pointarrow" pos="0.1 0 0" size="0.05 0.05 0.05" type="box" rgba="0.0039 0.1529 0.3961 1"/>
      <site name="agent" rgba="1 0 0 .1"/>
    </body>
  </worldbody>
  <!-- point.xml: sensors, in its order -->
  <sensor>
    <accelerometer site="agent" name="accelerometer"/>
    <velocimeter site="agent" name="velocimeter"/>
    <gyro site="agent" name="gyro"/>
    <magnetometer site="agent" name="magnetometer"/>
    <subtreecom body="agent" name="subtreecom"/>
    <subtreelinvel body="agent" name="subtreelinvel"/>
    <subtreeangmom body="agent" name="subtreeangmom"/>
  </sensor>
  <!-- point.xml: actuators 'x' (site transmission, gear 0.3 along the site's x) and 'z' (velocity on joint z) -->
  <actuator>
    <motor gear="0.3 0 0 0 0 0" site="agent" name="x"/>
    <velocity gear="0.3" jointinparent="z" name="z"/>
  </actuator>
</mujoco>
