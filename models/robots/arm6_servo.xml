<!--
  A six-joint arm driven by position servos, of the kind MuJoCo Menagerie ships: each actuator is
  MuJoCo's <position> (force = kp (ctrl - q) - kv q_dot, limited by forcerange), its ctrl a target
  angle in rad. A plain MuJoCo model with no pirem task fields: the approximate model of the
  diagnosis's servo cases (python -m pirem.diagnose --approx models/robots/arm6_servo.xml ...);
  the blind suite's "real" arm is this file with physics hidden in it (benchmarks/hidden_more.py).
  Base yaw, shoulder, elbow, wrist pitch, wrist roll, wrist pitch; links of 2.0 / 1.5 / 1.0 /
  0.4 / 0.3 / 0.2 kg, joint damping 0.2-0.02 N m s/rad, armature 0.01-0.001 kg m^2.
-->
<mujoco model="arm6_servo">
  <compiler angle="radian"/>
  <option timestep="0.002" integrator="implicitfast" gravity="0 0 -9.81"/>
  <default>
    <joint type="hinge" limited="true"/>
    <geom type="capsule" contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <light pos="0 -2 2" dir="0 1 -1"/>
    <camera name="side" pos="0 -2.5 0.4" xyaxes="1 0 0 0 0 1"/>
    <body name="base" pos="0 0 0">
      <joint name="j1" axis="0 0 1" range="-2.5 2.5" damping="0.2" armature="0.01"/>
      <geom fromto="0 0 0 0 0 0.15" size="0.05" mass="2.0" rgba="0.4 0.4 0.4 1"/>
      <body name="upper" pos="0 0 0.15">
        <joint name="j2" axis="0 1 0" range="-2 2" damping="0.2" armature="0.01"/>
        <geom fromto="0 0 0 0.35 0 0" size="0.04" mass="1.5" rgba="0.3 0.5 0.8 1"/>
        <body name="fore" pos="0.35 0 0">
          <joint name="j3" axis="0 1 0" range="-2.5 2.5" damping="0.1" armature="0.005"/>
          <geom fromto="0 0 0 0.3 0 0" size="0.03" mass="1.0" rgba="0.8 0.5 0.3 1"/>
          <body name="wrist1" pos="0.3 0 0">
            <joint name="j4" axis="0 1 0" range="-2 2" damping="0.05" armature="0.002"/>
            <geom fromto="0 0 0 0.08 0 0" size="0.025" mass="0.4" rgba="0.5 0.8 0.3 1"/>
            <body name="wrist2" pos="0.08 0 0">
              <joint name="j5" axis="1 0 0" range="-2.5 2.5" damping="0.03" armature="0.001"/>
              <geom fromto="0 0 0 0.06 0 0" size="0.02" mass="0.3" rgba="0.3 0.8 0.8 1"/>
              <body name="hand" pos="0.06 0 0">
                <joint name="j6" axis="0 1 0" range="-2 2" damping="0.02" armature="0.001"/>
                <geom fromto="0 0 0 0.06 0.03 0" size="0.02" mass="0.2" rgba="0.8 0.3 0.6 1"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <position name="a1" joint="j1" kp="60" kv="4" ctrlrange="-2.5 2.5" forcerange="-40 40"/>
    <position name="a2" joint="j2" kp="80" kv="5" ctrlrange="-2 2" forcerange="-60 60"/>
    <position name="a3" joint="j3" kp="50" kv="3" ctrlrange="-2.5 2.5" forcerange="-40 40"/>
    <position name="a4" joint="j4" kp="10" kv="0.5" ctrlrange="-2 2" forcerange="-10 10"/>
    <position name="a5" joint="j5" kp="5" kv="0.2" ctrlrange="-2.5 2.5" forcerange="-6 6"/>
    <position name="a6" joint="j6" kp="4" kv="0.15" ctrlrange="-2 2" forcerange="-5 5"/>
  </actuator>
</mujoco>
