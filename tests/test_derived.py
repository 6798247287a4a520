"""Route (b): the approximate model derived from the MJCF itself (pirem.derived).

References: the analytic pendulum (the derived model of the pendulum wall plant must be the
paper's pendulum, simulated by MuJoCo instead of integrated in JAX), MuJoCo with the marked
element removed by hand, and the CLI for bad input.
"""
import json
import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from pirem import approx, derived, plant as plants, runs, system
from pirem.errors import UserError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARM = os.path.join(ROOT, "models", "arm_friction.xml")


def _as_derived(src_path, tmp_path, unmodeled=None, name="derived.xml"):
    """A copy of a shipped plant with pirem.approx = mjcf (and another pirem.unmodeled)."""
    text = open(src_path, encoding="utf-8").read()
    text = re.sub(r'<text name="pirem.approx" data="[^"]*"/>', '<text name="pirem.approx" data="mjcf"/>', text)
    if unmodeled is not None:     # "" drops the element (MJCF has no empty text)
        text = re.sub(r'<text name="pirem.unmodeled" data="[^"]*"/>',
                      f'<text name="pirem.unmodeled" data="{unmodeled}"/>' if unmodeled else "", text)
    text = text.replace('data="theta:0.2"', 'data="hinge:0.2"')   # the state is named by its joint
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def _torques(p, seconds=4.0):
    dt = p.task.ctrl_dt
    t = np.arange(int(round(seconds / dt))) * dt
    return 0.8 * p.task.u_max * np.sin(2.1 * t) * np.cos(0.7 * t)


def test_the_derived_pendulum_is_the_analytic_pendulum(tmp_path):
    """pendulum_wall.xml with pirem.approx = mjcf: its state is the hinge's, its derived model
    leaves the wall spring out, and 4 s of a fixed torque sequence on it agree with the paper's
    analytic pendulum (route (a), RK4 in JAX) to 1e-3 rad, while the plant itself (with the
    wall) departs from it by more than 0.1 rad."""
    path = _as_derived(os.path.join(ROOT, "models", "pendulum_wall.xml"), tmp_path)
    p = plants.load(path)
    a = plants.load(os.path.join(ROOT, "models", "pendulum_wall.xml"))
    assert p.state_names == ("hinge", "hinge_dot") and p.approx.name == "mjcf"
    assert p.derived_marks == "wall_spring" and p.angle_idx == (0,)
    us = _torques(p)
    it = iter(us)
    x0 = np.array([0.1, 0.0])
    tr = plants.rollout(p, lambda x: next(it), np.random.default_rng(0), noise=False, model=p.derived, x0=x0)
    xa = approx.open_loop(a.approx, a.approx_params, jnp.asarray(x0), jnp.asarray(us), p.task.ctrl_dt,
                          max(1, int(round(p.task.ctrl_dt / 0.004))))
    assert len(tr.u) == len(us)
    assert np.abs(np.asarray(xa[:, 0]) - tr.x_true[:, 0]).max() < 1e-3
    # full torque drives the rod past the wall face (2.8 rad): there the plant departs
    push = lambda x: p.task.u_max  # noqa: E731
    real = plants.rollout(p, push, np.random.default_rng(0), noise=False, x0=x0)
    free = plants.rollout(p, push, np.random.default_rng(0), noise=False, x0=x0, model=p.derived)
    assert real.x_true[:, 0].max() > 2.8
    assert np.abs(free.x_true[:, 0] - real.x_true[:, 0]).max() > 0.1


def test_the_arm_derived_model_is_the_arm_without_its_friction():
    """The proof plant: the derived model equals the MJCF with frictionloss set to 0 by hand
    (bit for bit), and the friction changes a rollout of the same torques by > 0.1 rad."""
    p = plants.load(ARM)
    assert p.approx.name == "mjcf" and p.state_names == ("shoulder", "shoulder_dot")
    assert p.derived_marks == "shoulder.frictionloss" and p.model.dof_frictionloss[0] == 0.5
    by_hand = mujoco.MjModel.from_xml_path(ARM)
    by_hand.dof_frictionloss[0] = 0.0
    us = _torques(p)
    runs = []
    for model in (p.derived, by_hand, p.model):
        it = iter(us)
        runs.append(plants.rollout(p, lambda x: next(it), np.random.default_rng(0), noise=False, model=model))
    np.testing.assert_array_equal(runs[0].x_true, runs[1].x_true)
    assert np.abs(runs[0].x_true[:, 0] - runs[2].x_true[:, 0]).max() > 0.1


def test_every_kind_of_mark_is_made_inert(tmp_path):
    """tendon (stiffness, damping, friction), geom (contacts), equality, joint attributes."""
    xml = """<mujoco><worldbody>
      <body name="b"><joint name="j" type="hinge" damping="0.3" frictionloss="0.2" stiffness="2"
         armature="0.01"/><geom name="g" type="sphere" size="0.1" pos="0 0 -1" mass="1"/></body>
      <body name="c" pos="1 0 0"><joint name="k" type="slide" axis="1 0 0"/>
        <geom name="h" type="box" size="0.1 0.1 0.1" mass="1"/></body></worldbody>
      <tendon><fixed name="t" stiffness="5" damping="1" frictionloss="0.1"><joint joint="j" coef="1"/></fixed></tendon>
      <equality><joint name="e" joint1="j" joint2="k"/></equality>
      <actuator><motor name="m" joint="j" ctrlrange="-1 1"/></actuator></mujoco>"""
    mj = mujoco.MjModel.from_xml_string(xml)
    marks = derived.parse_marks(mj, "t g e j.damping j.frictionloss j.stiffness j.armature", "x.xml")
    out = derived.without(mj, marks)
    assert (out.tendon_stiffness[0], out.tendon_damping[0], out.tendon_frictionloss[0]) == (0, 0, 0)
    assert (out.geom_contype[0], out.geom_conaffinity[0]) == (0, 0)
    assert out.eq_active0[0] == 0
    assert (out.dof_damping[0], out.dof_frictionloss[0], out.jnt_stiffness[0], out.dof_armature[0]) == (0, 0, 0, 0)
    # the original is untouched, and the unmarked geom keeps its contacts
    assert mj.tendon_stiffness[0] == 5 and mj.dof_frictionloss[0] == 0.2 and out.geom_contype[1] == 1
    sm = derived.state_model(mj, "x.xml")
    assert sm.state_names == ("j", "j_dot", "k", "k_dot") and sm.slide_joints == ("k",) and sm.actuated == "j"


@pytest.mark.parametrize("unmodeled,expect", [
    ("", "marks nothing"),
    ("torque", "cannot leave out the control"),
    ("hinge", "a joint is part of the state"),
    ("nosuch", "which is not a tendon, geom or equality"),
    ("hinge.frictionloss", "has no frictionloss (it is 0)"),
    ("hinge.mass", "use one of damping, frictionloss, stiffness, armature"),
    ("pole", "has no contacts"),
    ("elbow.damping", "names joint 'elbow', which the model does not have"),
])
def test_a_model_that_cannot_be_derived_is_refused_in_one_line(tmp_path, unmodeled, expect):
    path = _as_derived(os.path.join(ROOT, "models", "pendulum_wall.xml"), tmp_path, unmodeled)
    with pytest.raises(UserError, match=re.escape(expect)):
        plants.load(path)


@pytest.mark.parametrize("unmodeled,expect", [("", "marks nothing"), ("torque", "cannot leave out the control")])
def test_the_cli_refuses_an_underivable_model_with_exit_2(tmp_path, unmodeled, expect):
    path = _as_derived(os.path.join(ROOT, "models", "pendulum_wall.xml"), tmp_path, unmodeled)
    r = subprocess.run([sys.executable, "-m", "pirem.train", path, "--out", str(tmp_path / "run")],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2 and expect in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert not (tmp_path / "run").exists()


def test_the_nominal_is_pi_a_simulated_on_the_derived_model():
    """x^a_t of route (b): MuJoCo on the derived model, no noise, from the start state."""
    import jax

    from pirem import policy

    p = plants.load(ARM)
    params = policy.init_params(jax.random.PRNGKey(0), jnp.zeros(2), jnp.array([1.0, 4.0]), 10)
    nom = system.for_plant(p, 0.02, "mujoco").nominal(params, p.task.start, p.horizon, p.task.u_max)
    assert nom.xa.shape == (p.horizon + 1, 2) and nom.ua.shape == (p.horizon, 1)
    act = policy.controller(params, p.task.u_max)
    by_hand = plants.rollout(p, act, np.random.default_rng(5), noise=False, model=p.derived)
    np.testing.assert_allclose(nom.xa, by_hand.x_true, atol=1e-12)
    assert np.abs(np.asarray(nom.xa) - plants.rollout(p, act, np.random.default_rng(5), noise=False).x_true).max() > 1e-3
    # the derived model's JAX copy (RK4 over 20 ms substeps) agrees to 1e-4
    copy = system.for_plant(p, 0.02, "jax").nominal(params, p.task.start, p.horizon, p.task.u_max)
    np.testing.assert_allclose(copy.xa, by_hand.x_true, atol=1e-4)


SMALL_ARM = """<mujoco model="tiny_arm">
  <option timestep="0.005" integrator="RK4"/>
  <custom>
    <text name="pirem.approx" data="mjcf"/>
    <text name="pirem.unmodeled" data="joint0.frictionloss"/>
    <text name="pirem.success" data="joint0:0.3"/>
    <numeric name="pirem.start" data="0 0"/>
    <numeric name="pirem.goal" data="1.2 0"/>
    <numeric name="pirem.ctrl_dt" data="0.1"/>
    <numeric name="pirem.horizon_s" data="1.5"/>
    <numeric name="pirem.cost_width" data="0.5"/>
    <numeric name="pirem.noise_std" data="0.01 0.01"/>
  </custom>
  <worldbody>
    <camera name="cam" pos="0 -3 0.5" xyaxes="1 0 0 0 0 1"/>
    <body name="arm"><joint name="joint0" type="hinge" axis="0 1 0" damping="0.05" frictionloss="0.3"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.03" mass="0.5" contype="0" conaffinity="0"/></body>
  </worldbody>
  <actuator><motor name="drive" joint="joint0" ctrlrange="-3 3"/></actuator>
</mujoco>
"""


@pytest.mark.slow
def test_a_new_plant_trains_by_route_b_through_the_cli(tmp_path):
    """A plant no code names, written to a temporary directory, trained through the CLI:
    pi^a by PILCO on the derived model (2 simulated rollouts), then one PI-REM iteration on
    the real plant. The run directory holds the search and the nominal the loop used."""
    path = tmp_path / "tiny_arm.xml"
    path.write_text(SMALL_ARM)
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "pirem.train", str(path), "--max-rollouts", "2", "--out", str(out),
                        "--set", "pia_sim_rollouts=2", "--set", "policy_iters=20", "--set", "gp_steps=10",
                        "--set", "eval_rollouts=1", "--set", "gp_max_points=8", "--set", "derived=mujoco",
                        "--quiet", "--no-plots"],
                       capture_output=True, text=True, cwd=ROOT, timeout=400)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert 1 <= s["rollouts"] <= 2 and s["simulation_time_s"] > 0
    inner = json.loads((out / "pia_search" / "summary.json").read_text())
    assert inner["method"] == "pilco" and 1 <= inner["rollouts"] <= 2
    p = plants.load(str(path))
    pia = runs.load_policy_file(str(out / "pia_search" / "policies" / "final.npz"))
    r1 = np.load(out / "rollouts" / "rollout_01.npz")
    np.testing.assert_allclose(r1["xa"], system.for_plant(p, 0.02, "mujoco").nominal(
        pia, p.task.start, p.horizon, p.task.u_max).xa, atol=1e-9)
    assert list(r1["state_names"]) == ["joint0", "joint0_dot"]
    # 15 points per rollout > gp_max_points = 8: the learning before rollout 2 used the sparse GP
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and not rows[0]["success"]      # pi^a fails the real plant (seed 0)
    assert rows[1]["gp"] == "fitc" and rows[1]["n_gp_points"] == 8


def test_a_derived_replan_is_pilco_from_the_policy_so_far(tmp_path):
    """A re-plan on a corrected derived model (``search.pilco_in_simulation`` with ``start``) is
    PILCO+pi^a from the policy so far: its first simulated rollout runs that policy, and with one
    simulated rollout it returns that policy unchanged. Discovery, even when the run's setting
    asks for it, is off inside the search (it ran, and before this change raised for PILCO)."""
    from pirem import loop, policy, search
    from pirem.config import Config, with_overrides
    path = tmp_path / "tiny_arm.xml"
    path.write_text(SMALL_ARM)
    p = plants.load(str(path))
    start = policy.init_params(jax.random.PRNGKey(3), jnp.asarray(p.task.start), jnp.ones(2), 5)
    start = start._replace(targets=start.targets * 50.0)          # a policy that moves the arm
    cfg = with_overrides(Config(), ["seed=0", "pia.sim_rollouts=1", "discover=on", "eval.rollouts=0"])
    got = search.pilco_in_simulation(p, cfg, str(tmp_path), loop.run, "pia_search_after01", start=start)
    inner = json.loads((tmp_path / "pia_search_after01" / "summary.json").read_text())
    assert inner["method"] == "pilco+pia" and inner["rollouts"] == 1 and "discovered_effects" not in inner
    for a, b in zip(got, start):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    r1 = np.load(tmp_path / "pia_search_after01" / "rollouts" / "rollout_01.npz")
    act = policy.controller(start, p.task.u_max)
    np.testing.assert_allclose(r1["u"], [act(x) for x in r1["x_meas"][:-1]], atol=1e-9)
    assert np.ptp(r1["x_true"][:, 0]) > 0.05                     # ... and it moved
