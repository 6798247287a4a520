<!-- How Gymnasium's Pendulum-v1 is drawn (models/pendulum_v1.toml's draw field): a 1 m rod on the
     hinge "hinge", theta = 0 hanging, and the motor of its action space (|u| <= 2 N m). It is not
     simulated: pirem.render poses it at each recorded state. -->
<mujoco model="pendulum_v1_draw">
  <compiler angle="radian"/>
  <visual>
    <global offwidth="1280" offheight="960"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1=".35 .45 .55" rgb2="0.02 0.02 0.04" width="256" height="256"/>
    <texture name="grid" type="2d" builtin="checker" rgb1=".2 .3 .4" rgb2=".1 .15 .2" width="300" height="300"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance=".1"/>
  </asset>
  <worldbody>
    <light pos="0 -3 4" dir="0 1 -1"/>
    <geom name="floor" type="plane" pos="0 0 -0.2" size="4 4 .1" material="grid" contype="0" conaffinity="0"/>
    <camera name="side" pos="0 -4.2 1.5" xyaxes="1 0 0 0 0 1"/>
    <geom name="support" type="cylinder" fromto="0 0.12 -0.2 0 0.12 1.5" size="0.03" rgba=".5 .5 .5 1" contype="0" conaffinity="0"/>
    <body name="rod" pos="0 0 1.5">
      <joint name="hinge" type="hinge" axis="0 1 0"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0 0 -1" size="0.04" mass="1" rgba=".85 .3 .25 1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="torque" joint="hinge" ctrllimited="true" ctrlrange="-2 2"/>
  </actuator>
</mujoco>
