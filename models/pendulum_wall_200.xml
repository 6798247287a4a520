<!-- Pendulum swing-up against a compliant wall (PI-REM paper, Sec. 3, Table 1, 200 N/m).

  Real plant: uniform rod, m = 1 kg, l = 1 m, I = m l^2 / 12 about its midpoint,
  hinge damping b = 0.01 N m s/rad, g = 9.81 m/s^2, torque motor |u| <= 15 N m.
  theta = 0 hangs down; positive torque increases theta.

  The wall: a compliant bumper beside the pivot whose face the rod touches at r = 0.3 m from
  the hinge when theta = theta_w = 2.65 rad (0.49 rad before upright). Its spring (200 N/m) acts
  along the contact normal at the point of contact, only while the rod presses into it: the
  fixed tendon 'wall_spring' measures the contact point's arc length r*theta (coef = r), and its
  dead-band spring length [-1e6, r*theta_w] makes it exert -k (r theta - r theta_w) along the
  arc, i.e. a torque -k r^2 (theta - theta_w) = -18 N m/rad * (theta - theta_w) beyond the face
  and nothing before it. This is exact in MuJoCo (a passive force, not the contact solver's
  soft constraint) and stable at 500 N/m with the 0.5 ms RK4 timestep.
  Why there: the goal band |theta - pi| <= 0.2 lies inside the spring's range, so holding it
  means compensating the spring (at theta = pi - 0.2 it pushes back with 5.25 N m on top of
  gravity's 0.97 N m), as in the paper's "has to compensate for the external forces". The
  approximate model (pirem.approx 'pendulum') leaves the wall out, so pi^a stalls short of the band.
-->
<mujoco model="pendulum_wall_200">
  <compiler angle="radian"/>
  <option timestep="0.0005" integrator="RK4" gravity="0 0 -9.81"/>

  <custom>
    <text name="pirem.approx" data="pendulum"/>
    <text name="pirem.unmodeled" data="wall_spring"/>
    <text name="pirem.success" data="theta:0.2"/>
    <numeric name="pirem.start" data="0 0"/>
    <numeric name="pirem.goal" data="3.141592653589793 0"/>
    <numeric name="pirem.ctrl_dt" data="0.05"/>
    <numeric name="pirem.horizon_s" data="4"/>
    <numeric name="pirem.cost_width" data="0.35"/>
    <numeric name="pirem.noise_std" data="0.01 0.01"/>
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
    <geom name="floor" type="plane" pos="0 0 -0.2" size="4 4 .1" material="grid" contype="0" conaffinity="0"/>
    <camera name="side" pos="0 -4.2 1.5" xyaxes="1 0 0 0 0 1"/>
    <geom name="support" type="cylinder" fromto="0 0.12 -0.2 0 0.12 1.5" size="0.03" rgba=".5 .5 .5 1" contype="0" conaffinity="0"/>
    <!-- The bumper: its face is the radial plane at theta_w = 2.65 rad, touched at r = 0.3 m. -->
    <body name="wall" pos="0 0 1.5">
      <geom name="wall" type="box" pos="-0.1152 0 0.2786" euler="0 -0.4916 0" size="0.03 0.1 0.15" rgba=".8 .5 .3 1" contype="0" conaffinity="0"/>
      <!-- Drawn only (no mass, no contact): the bumper's spring and its mount. -->
      <geom name="wall_spring_visual" type="capsule" fromto="-0.0888 0.04 0.2928 0.0611 0.04 0.3730" size="0.012" rgba=".9 .8 .2 1" contype="0" conaffinity="0" mass="0"/>
      <geom name="wall_spring_visual2" type="capsule" fromto="-0.0888 -0.04 0.2928 0.0611 -0.04 0.3730" size="0.012" rgba=".9 .8 .2 1" contype="0" conaffinity="0" mass="0"/>
      <geom name="wall_mount" type="box" pos="0.0743 0 0.3801" euler="0 -0.4916 0" size="0.015 0.1 0.15" rgba=".4 .4 .4 1" contype="0" conaffinity="0" mass="0"/>
    </body>
    <body name="pole" pos="0 0 1.5">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0.01"/>
      <inertial pos="0 0 -0.5" mass="1" diaginertia="0.0833333333333 0.0833333333333 1e-6"/>
      <geom name="pole" type="capsule" fromto="0 0 0 0 0 -1" size="0.03" rgba=".2 .6 .9 1" contype="0" conaffinity="0"/>
      <site name="tip" pos="0 0 -1" size="0.04" rgba=".9 .9 .2 1"/>
    </body>
  </worldbody>

  <tendon>
    <fixed name="wall_spring" stiffness="200" springlength="-1000000 0.7950">
      <joint joint="hinge" coef="0.3"/>
    </fixed>
  </tendon>

  <actuator>
    <motor name="torque" joint="hinge" gear="1" ctrllimited="true" ctrlrange="-15 15"/>
  </actuator>
</mujoco>
