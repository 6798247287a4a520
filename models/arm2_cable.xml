<!-- A two-link arm with two torque motors and an elastic cable: a reach under gravity (issue 35's
  two-motor plant).

  No code names this plant. Its approximate model is derived from this file (pirem.approx
  "mjcf"): the same MJCF without the cable, simulated by MuJoCo.

  Real plant: the links of models/robots/arm2.xml (0.4 m / 1.0 kg and 0.35 m / 0.6 kg capsules)
  on hinges 'shoulder' and 'elbow' with geared joints' viscous damping of 1.0 / 0.4 N m s/rad
  (0 hangs straight down, positive swings the arm towards -x; the state is shoulder,
  shoulder_dot, elbow, elbow_dot), driven by two torque motors, |u| <= 10 N m at the shoulder
  and 3 N m at the elbow. An elastic cable (a spatial tendon of 8 N/m, slack below 0.5 m: MuJoCo's
  springlength dead band "0 0.5") runs from a hook 0.2 m above the floor, 0.6 m out from the
  post, to the wrist. Hanging, it pulls with 1.2 N; at the goal with 6.3 N, 3.8 N m against the
  shoulder and 1.3 N m against the elbow (gravity there needs 4.9 and 0.6 N m).
  The task: from hanging still, reach the raised posture shoulder = 1.6 rad, elbow = 0.9 rad (the
  hand above the shoulder's height, out towards the anchor) within 1.5 s and hold it.

  Unmodeled: the cable (tendon 'cable'). The derived model has the links, gravity, damping and
  motors; the cable's pull is the physics the real arm has and the model leaves out, so pi^a
  holds the wrong torques and the hand settles away from the goal.
-->
<mujoco model="arm2_cable">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="RK4" gravity="0 0 -9.81"/>

  <custom>
    <text name="pirem.approx" data="mjcf"/>
    <text name="pirem.unmodeled" data="cable"/>
    <text name="pirem.success" data="shoulder:0.15 elbow:0.15"/>
    <numeric name="pirem.start" data="0 0 0 0"/>
    <numeric name="pirem.goal" data="1.6 0 0.9 0"/>
    <numeric name="pirem.ctrl_dt" data="0.1"/>
    <numeric name="pirem.horizon_s" data="3"/>
    <numeric name="pirem.cost_width" data="0.3 3 0.3 3"/>
    <numeric name="pirem.noise_std" data="0.01 0.01 0.01 0.01"/>
  </custom>

  <visual>
    <global offwidth="1280" offheight="960"/>
  </visual>

  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1=".45 .4 .35" rgb2="0.03 0.02 0.02" width="256" height="256"/>
    <texture name="grid" type="2d" builtin="checker" rgb1=".3 .3 .3" rgb2=".15 .15 .15" width="300" height="300"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance=".1"/>
  </asset>

  <worldbody>
    <light pos="0 -3 4" dir="0 1 -1"/>
    <geom name="floor" type="plane" pos="0 0 0" size="4 4 .1" material="grid" contype="0" conaffinity="0"/>
    <camera name="side" pos="-0.3 -3.2 1.2" xyaxes="1 0 0 0 0 1"/>
    <geom name="post" type="box" pos="0 0.1 0.65" size="0.04 0.03 0.65" rgba=".45 .45 .45 1" contype="0" conaffinity="0"/>
    <geom name="hook" type="box" pos="-0.6 0 0.1" size="0.05 0.05 0.1" rgba=".45 .45 .45 1" contype="0" conaffinity="0"/>
    <site name="anchor" pos="-0.6 0 0.2" size="0.03" rgba=".9 .8 .2 1"/>
    <body name="upper" pos="0 0 1.2">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="1.0"/>
      <geom name="upper" type="capsule" fromto="0 0 0 0 0 -0.4" size="0.025" mass="1.0" rgba="0.3 0.5 0.8 1" contype="0" conaffinity="0"/>
      <body name="fore" pos="0 0 -0.4">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.4"/>
        <geom name="fore" type="capsule" fromto="0 0 0 0 0 -0.35" size="0.02" mass="0.6" rgba="0.8 0.5 0.3 1" contype="0" conaffinity="0"/>
        <site name="wrist" pos="0 0 -0.35" size="0.025" rgba=".9 .9 .9 1"/>
      </body>
    </body>
  </worldbody>

  <tendon>
    <spatial name="cable" stiffness="8" springlength="0 0.5" width="0.006" rgba=".9 .8 .2 1">
      <site site="anchor"/>
      <site site="wrist"/>
    </spatial>
  </tendon>

  <actuator>
    <motor name="shoulder_motor" joint="shoulder" gear="1" ctrllimited="true" ctrlrange="-10 10"/>
    <motor name="elbow_motor" joint="elbow" gear="1" ctrllimited="true" ctrlrange="-3 3"/>
  </actuator>
</mujoco>
