"""The differentiable copy of a derived model (pirem/approx/rigid.py) against MuJoCo: its
accelerations equal mj_forward's at random states and controls (to 1e-9 relative) on the shipped
plants, a two-motor arm, a six-servo arm and a model with every element it holds; what it cannot
hold is named; on the pendulum it steps exactly as the analytic model. Trees of up to
symbolic.MAX_DOF dofs take M and the bias in closed form, deeper ones (the six-servo arm) the
numeric form; the model with every element is checked in both."""
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from pirem import approx, derived, plant, system
from pirem.approx import rigid, symbolic

ROOT = os.path.join(os.path.dirname(__file__), "..", "models")

EVERYTHING = """<mujoco><option gravity="0.5 -0.3 -9.81"/>
  <worldbody><body name="cart" pos="0 0 1" euler="0.1 0.2 0.3">
      <joint name="rail" type="slide" axis="1 0.2 0" damping="0.3" armature="0.05" stiffness="2" springref="0.1"/>
      <geom type="box" size=".1 .1 .1" mass="0.7"/>
      <body name="link" pos="0.1 0 0" quat="0.9 0.1 0.3 0.2">
        <joint name="hinge" type="hinge" axis="0 1 0.3" pos="0 0.02 0.01" damping="0.05" ref="0.2"/>
        <geom type="capsule" fromto="0 0 0 0.05 0 -0.5" size="0.02" mass="0.4"/>
        <body name="tip" pos="0.05 0 -0.5"><joint name="wrist" type="hinge" axis="1 0 0" armature="0.01"/>
          <inertial pos="0.02 0.01 -0.1" mass="0.2" diaginertia="0.003 0.002 0.001" euler="0.3 0.1 0"/></body>
      </body></body></worldbody>
  <tendon><fixed name="couple" stiffness="4" damping="0.2" springlength="-0.1 0.2">
    <joint joint="hinge" coef="0.5"/><joint joint="wrist" coef="-0.3"/></fixed></tendon>
  <actuator><motor joint="rail" gear="3" ctrlrange="-2 2" forcerange="-4 4"/>
    <position joint="hinge" kp="5" kv="0.4" ctrlrange="-1 1"/>
    <general joint="wrist" gainprm="2" biastype="affine" biasprm="0.1 -1 -0.2" ctrlrange="-1 1"/></actuator>
</mujoco>"""


def _accelerations(mj, symbolic_form=True):
    base = derived.state_model(mj, "test")
    model = rigid.copy(mj, base, symbolic_form)
    assert ("-numeric-" in model.name) == (not symbolic_form or mj.nv > symbolic.MAX_DOF)
    rng = np.random.default_rng(0)
    n = 24
    x = rng.uniform(-1.2, 1.2, (n, len(base.state_names)))
    ctrl = rng.uniform(-1.5, 1.5, (n, mj.nu)) * np.maximum(mj.actuator_ctrlrange[:, 1], 1.0)
    dof = [mj.jnt_dofadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in base.joints]
    adr = [mj.jnt_qposadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in base.joints]
    data, want = mujoco.MjData(mj), np.empty((n, len(dof)))
    for k in range(n):
        mujoco.mj_resetData(mj, data)
        data.qpos[adr], data.qvel[dof], data.ctrl[:] = x[k, 0::2], x[k, 1::2], ctrl[k]
        mujoco.mj_forward(mj, data)
        want[k] = data.qacc[dof]
    got = np.asarray(jax.jit(jax.vmap(model.dynamics, in_axes=(None, 0, 0)))({}, x, ctrl))[:, 1::2]
    return got, want


@pytest.mark.parametrize("name", ["arm_friction.xml", "pendulum_wall.xml", "robots/arm2.xml", "robots/arm6_servo.xml"])
def test_the_copy_accelerates_as_mujoco_on_the_shipped_models(name):
    """The derived arm (its friction left out), the pendulum with its wall tendon acting, two motors, six position servos
    (joint limits out of reach: the states stay inside every range)."""
    p = plant.load(os.path.join(ROOT, name)) if name == "arm_friction.xml" else None
    mj = p.derived if p is not None else mujoco.MjModel.from_xml_path(os.path.join(ROOT, name))
    mj.jnt_limited[:] = 0
    got, want = _accelerations(mj)
    assert np.max(np.abs(got - want)) <= 1e-9 * max(1.0, np.max(np.abs(want))), np.max(np.abs(got - want))


@pytest.mark.parametrize("symbolic_form", [True, False])
def test_the_copy_holds_every_element_it_claims(symbolic_form):
    """A slide and two hinges on rotated bodies with offset anchors and a reference angle, armature,
    joint springs and damping, a fixed tendon with a dead-band spring and damping, a geared motor at
    its force limit, a position servo and a general affine actuator, tilted gravity; M and the bias
    in closed form (SymPy) and evaluated numerically."""
    got, want = _accelerations(mujoco.MjModel.from_xml_string(EVERYTHING), symbolic_form)
    assert np.max(np.abs(got - want)) <= 1e-9 * np.max(np.abs(want)), np.max(np.abs(got - want))


@pytest.mark.parametrize("edit,why", [
    ('<joint name="wrist" type="hinge" axis="1 0 0" armature="0.01"/>', "a free or ball joint"),
    ('<equality><joint joint1="rail" joint2="hinge"/></equality></mujoco>', "equality constraints"),
    ('contype', "contacts")])
def test_what_it_cannot_hold_is_named(edit, why):
    text = EVERYTHING
    if why == "a free or ball joint":
        text = text.replace("</worldbody>", '<body name="ball"><freejoint/><geom size=".1" mass="1"/></body></worldbody>')
    elif why == "equality constraints":
        text = text.replace("</mujoco>", edit)
    else:
        text = text.replace('<worldbody>', '<worldbody><geom type="plane" size="5 5 .1"/>').replace(
            'mass="0.4"/>', 'mass="0.4" contype="1" conaffinity="1"/>')
    assert rigid.unsupported(mujoco.MjModel.from_xml_string(text)) == why


def test_a_derived_pendulum_steps_as_the_analytic_one(tmp_path):
    """pendulum_wall with its approximate model derived from the file: the copy steps exactly as
    the analytic pendulum over a control period (RK4 on the same equations)."""
    with open(os.path.join(ROOT, "pendulum_wall.xml")) as f:
        text = f.read().replace('data="pendulum"/>', 'data="mjcf"/>').replace('data="theta:0.2"', 'data="hinge:0.2"')
    (tmp_path / "p.xml").write_text(text)
    a = system.for_plant(plant.load(os.path.join(ROOT, "pendulum_wall.xml")), 0.02)
    b = system.for_plant(plant.load(str(tmp_path / "p.xml")), 0.02)
    assert isinstance(b, system.Analytic) and b.n_sub == a.n_sub
    assert isinstance(system.for_plant(plant.load(str(tmp_path / "p.xml")), 0.02, "mujoco"), system.Simulated)
    for x, u in (([0.3, 0.1], 0.0), ([2.0, -1.0], 2.0), ([3.0, 2.0], -4.0)):
        np.testing.assert_allclose(b.step(jnp.array(x), u), a.step(jnp.array(x), u), atol=1e-12)


FRICTION = """<mujoco><option timestep="0.001"/>
  <worldbody><body name="cart"><joint name="slider" type="slide" axis="1 0 0" frictionloss="1.5"/>
      <geom type="box" size=".1 .1 .1" mass="1"/>{pole}</body></worldbody>
  <actuator><motor joint="slider" gear="10" ctrlrange="-1 1"/></actuator></mujoco>"""
POLE = """<body name="pole"><joint name="hinge" type="hinge" axis="0 1 0" frictionloss="0.02"/>
        <geom type="capsule" fromto="0 0 0 0 0 0.5" size="0.02" mass="0.1"/></body>"""


def _against_mujoco(mj, x0, us, dt=0.1, n_sub=10):
    """The copy's RK4 trajectory and MuJoCo's (mj_step at the file's 1 ms) under the controls us."""
    model = rigid.copy(mj, derived.state_model(mj, "test"))
    step = jax.jit(lambda x, u: approx.rk4_step(model.dynamics, {}, x, u, dt, n_sub))
    data = mujoco.MjData(mj)
    data.qpos[:], data.qvel[:] = x0[0::2], x0[1::2]
    got, want = [jnp.asarray(x0, dtype=jnp.float64)], [np.asarray(x0, float)]
    for u in us:
        data.ctrl[0] = u
        for _ in range(round(dt / mj.opt.timestep)):
            mujoco.mj_step(mj, data)
        want.append(np.ravel(np.column_stack([data.qpos, data.qvel])))
        got.append(step(got[-1], jnp.array([u])))
    return np.asarray(got), np.asarray(want)


def test_friction_loss_holds_a_stuck_joint_and_slides_as_mujocos():
    """A cart with 1.5 N of friction loss: pushed with 1 N for 1 s it stays where it is; with
    2.5 N it slides at (2.5 - 1.5) / 1 m/s^2 (0.5 m in 1 s), as in MuJoCo, to 2 mm. A smoothed
    Coulomb force (tanh over 0.05 m/s) lets the 1 N push creep at 0.05 atanh(1 / 1.5) = 4 cm/s."""
    mj = mujoco.MjModel.from_xml_string(FRICTION.format(pole=""))
    for push, moved in ((0.1, 0.0), (0.25, 0.5)):
        got, want = _against_mujoco(mj, [0.0, 0.0], [push] * 10)
        assert abs(want[-1, 0] - moved) <= 0.01, want[-1]
        assert np.max(np.abs(got[:, 0] - want[:, 0])) <= 2e-3, (got[-1], want[-1])


def test_friction_loss_on_a_cart_pole_follows_mujoco():
    """Both joints with friction loss, the pole falling from 0.3 rad under pushes below and above
    the cart's 1.5 N: open loop over 4 s the copy stays within 1 cm and 0.08 rad of MuJoCo (the
    smoothed Coulomb force it replaced: 3.7 cm and 0.10 rad)."""
    mj = mujoco.MjModel.from_xml_string(FRICTION.format(pole=POLE))
    us = np.concatenate([np.full(10, 0.1), np.full(10, -0.12), np.random.default_rng(0).uniform(-0.4, 0.4, 20)])
    got, want = _against_mujoco(mj, [0.0, 0.0, 0.3, 0.0], us)
    err = np.max(np.abs(got - want), axis=0)
    assert err[0] <= 0.01 and err[2] <= 0.08, err
