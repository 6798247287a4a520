<!--
  A two-link planar arm with two torque motors: a plain MuJoCo model, no pirem task fields.
  It is the approximate model of the diagnosis's multi-joint, multi-actuator cases
  (python -m pirem.diagnose --approx models/robots/arm2.xml ...): the "real" arm of the blind
  suite is this file with physics hidden in it (benchmarks/hidden.py). Links of 0.4 m / 1.0 kg
  and 0.35 m / 0.6 kg hanging under gravity, joint damping 0.05 / 0.03 N m s/rad, motors of
  gear 1 limited to +-4 and +-2 N m.
-->
<mujoco model="arm2">
  <option timestep="0.002" integrator="RK4" gravity="0 0 -9.81"/>
  <worldbody>
    <light pos="0 -2 2" dir="0 1 -1"/>
    <camera name="side" pos="0 -2.2 -0.3" xyaxes="1 0 0 0 0 1"/>
    <body name="upper" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.05"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.4" size="0.025" mass="1.0" rgba="0.3 0.5 0.8 1"/>
      <body name="fore" pos="0 0 -0.4">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.03"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.35" size="0.02" mass="0.6" rgba="0.8 0.5 0.3 1"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_motor" joint="shoulder" gear="1" ctrllimited="true" ctrlrange="-4 4"/>
    <motor name="elbow_motor" joint="elbow" gear="1" ctrllimited="true" ctrlrange="-2 2"/>
  </actuator>
</mujoco>
