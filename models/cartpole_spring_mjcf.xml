<!-- Cart-pole swing-up with the cart tied to a wall by a spring (PI-REM paper, Sec. 3, Table 2, 25 N/m).

  Real plant: cart m_c = 0.5 kg on a horizontal slide joint with viscous friction b = 0.1 N s/m;
  pole: uniform rod m_p = 0.5 kg, l = 0.5 m (I = m_p l^2 / 12 about its midpoint), on a frictionless
  hinge; theta = 0 hangs down, positive theta swings the tip towards +p; g = 9.81 m/s^2. A force
  motor drives the cart, |u| <= 10 N.

  The tether: a spatial tendon from a site on the wall (x = -2.27 m) to a site on the cart's left
  face, stiffness 25 N/m, rest length 2.15 m = its length at p = 0. The two sites stay on one
  horizontal line, 3.5 cm above the rail so the tether is drawn beside it rather than inside it, so it pulls the cart with exactly -25 N/m * p along the rail, both ways
  (a passive force, not a contact), and it is drawn in the scene. The approximate model
  (pirem.approx 'cartpole') leaves it out.

  This copy (cartpole_spring_mjcf.xml) is the same plant with the approximate model derived from
  the file (pirem.approx 'mjcf': the file without its tether), as a user's own cart-pole would
  have it; its state is named after its joints (slider, hinge).
-->
<mujoco model="cartpole_spring_mjcf">
  <compiler angle="radian"/>
  <option timestep="0.001" integrator="RK4" gravity="0 0 -9.81"/>

  <custom>
    <text name="pirem.approx" data="mjcf"/>
    <text name="pirem.unmodeled" data="tether"/>
    <text name="pirem.success" data="slider:0.2 hinge:0.2"/>
    <numeric name="pirem.start" data="0 0 0 0"/>
    <numeric name="pirem.goal" data="0 0 3.141592653589793 0"/>
    <numeric name="pirem.ctrl_dt" data="0.1"/>
    <numeric name="pirem.horizon_s" data="4"/>
    <numeric name="pirem.cost_width" data="0.5 3 0.5 3"/>
    <numeric name="pirem.noise_std" data="0.01 0.01 0.01 0.01"/>
  </custom>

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
    <geom name="floor" type="plane" pos="0 0 0" size="5 5 .1" material="grid" contype="0" conaffinity="0"/>
    <camera name="side" pos="0 -5.6 1.0" xyaxes="1 0 0 0 0 1"/>
    <geom name="rail" type="capsule" fromto="-2.3 0 1 2.3 0 1" size="0.012" rgba=".5 .5 .5 1" contype="0" conaffinity="0"/>
    <body name="wall" pos="-2.3 0 1">
      <geom name="wall" type="box" size="0.03 0.2 0.4" rgba=".8 .5 .3 1" contype="0" conaffinity="0"/>
      <site name="anchor" pos="0.03 0 0.035" size="0.02"/>
    </body>
    <body name="cart" pos="0 0 1">
      <joint name="slider" type="slide" axis="1 0 0" damping="0.1"/>
      <inertial pos="0 0 0" mass="0.5" diaginertia="0.001 0.001 0.001"/>
      <geom name="cart" type="box" size="0.12 0.06 0.05" rgba=".3 .3 .8 1" contype="0" conaffinity="0"/>
      <site name="hitch" pos="-0.12 0 0.035" size="0.02"/>
      <body name="pole" pos="0 -0.07 0">
        <joint name="hinge" type="hinge" axis="0 -1 0"/>
        <inertial pos="0 0 -0.25" mass="0.5" diaginertia="0.0104166666667 0.0104166666667 1e-6"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 -0.5" size="0.02" rgba=".2 .6 .9 1" contype="0" conaffinity="0"/>
        <site name="tip" pos="0 0 -0.5" size="0.03" rgba=".9 .9 .2 1"/>
      </body>
    </body>
  </worldbody>

  <tendon>
    <spatial name="tether" stiffness="25" springlength="2.15" width="0.01" rgba=".9 .8 .2 1">
      <site site="anchor"/>
      <site site="hitch"/>
    </spatial>
  </tendon>

  <actuator>
    <motor name="force" joint="slider" gear="1" ctrllimited="true" ctrlrange="-10 10"/>
  </actuator>
</mujoco>
