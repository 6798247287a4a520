<!-- A geared arm with Coulomb friction: swing-up through a stiff gearbox (issue 7's proof plant).

  No code names this plant. Its approximate model is derived from this file (pirem.approx
  "mjcf", pirem.derived): the same MJCF without the elements pirem.unmodeled marks, simulated by
  MuJoCo, and pi^a is found on it by PILCO in simulation.

  Real plant: a link of m = 1.2 kg and 0.8 m (a uniform box, centre of mass 0.4 m from the axis),
  on the hinge 'shoulder' with viscous damping 0.02 N m s/rad and a gearbox whose Coulomb
  friction holds up to 0.5 N m (MuJoCo joint frictionloss, a dry-friction constraint: the
  joint sticks while the net torque is below it). A torque motor, |u| <= 3 N m: below the
  gravity torque at horizontal (4.7 N m), so the arm must pump energy to swing up.
  shoulder = 0 hangs down; the goal is upright, shoulder = pi.

  Unmodeled: shoulder.frictionloss. The derived model keeps the link, the gravity, the damping
  and the motor; it leaves the gearbox friction out, which costs 0.5 N m (17 % of u_max) of
  every stroke, so pi^a loses energy it did not plan for and stalls below the goal.
-->
<mujoco model="arm_friction">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="RK4" gravity="0 0 -9.81"/>

  <custom>
    <text name="pirem.approx" data="mjcf"/>
    <text name="pirem.unmodeled" data="shoulder.frictionloss"/>
    <text name="pirem.success" data="shoulder:0.2"/>
    <numeric name="pirem.start" data="0 0"/>
    <numeric name="pirem.goal" data="3.141592653589793 0"/>
    <numeric name="pirem.ctrl_dt" data="0.1"/>
    <numeric name="pirem.horizon_s" data="4"/>
    <numeric name="pirem.cost_width" data="0.35"/>
    <numeric name="pirem.noise_std" data="0.01 0.01"/>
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
    <geom name="floor" type="plane" pos="0 0 -0.1" size="4 4 .1" material="grid" contype="0" conaffinity="0"/>
    <camera name="side" pos="0 -3.6 1.2" xyaxes="1 0 0 0 0 1"/>
    <geom name="post" type="box" pos="0 0.12 0.55" size="0.05 0.03 0.65" rgba=".45 .45 .45 1" contype="0" conaffinity="0"/>
    <geom name="gearbox" type="cylinder" fromto="0 0.09 1.2 0 0.03 1.2" size="0.09" rgba=".7 .55 .2 1" contype="0" conaffinity="0"/>
    <body name="link" pos="0 0 1.2">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.02" frictionloss="0.5"/>
      <inertial pos="0 0 -0.4" mass="1.2" diaginertia="0.064 0.064 1e-4"/>
      <geom name="link" type="box" pos="0 0 -0.4" size="0.03 0.02 0.4" rgba=".85 .3 .25 1" contype="0" conaffinity="0"/>
      <geom name="hand" type="sphere" pos="0 0 -0.8" size="0.05" rgba=".9 .9 .9 1" contype="0" conaffinity="0" mass="0"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="motor" joint="shoulder" gear="1" ctrllimited="true" ctrlrange="-3 3"/>
  </actuator>
</mujoco>
