"""Plants with several actuators: u is a vector (n_u,) everywhere, one entry per actuator.

References: the file's own ctrlranges (each control clipped to its actuator's), MuJoCo's ctrl
(what a rollout recorded is what MuJoCo got), the Gymnasium checker, the recordings' column
convention of pirem.diagnose (``u_ACTUATOR``), and the CLI for bad input and for one PI-REM
iteration on a two-motor plant no code names.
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

from pirem import plant as plants, policy, recordings, runs
from pirem.errors import UserError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARM2 = os.path.join(ROOT, "models", "arm2_cable.xml")
PENDULUM = os.path.join(ROOT, "models", "pendulum_wall.xml")


def _two_output_policy(p, scale=30.0, seed=0):
    params = policy.init_params(jax.random.PRNGKey(seed), jnp.asarray(p.task.start), jnp.ones(4), 10, p.task.n_u)
    return params._replace(targets=params.targets * scale)


def test_a_two_motor_plant_has_one_control_range_per_actuator():
    p = plants.load(ARM2)
    np.testing.assert_array_equal(p.task.u_max, [10.0, 3.0])
    assert p.task.n_u == 2 and p.derived is not None and p.derived_marks == "cable"


@pytest.mark.parametrize("edit,expect", [
    (lambda s: s.replace('ctrlrange="-3 3"', 'ctrlrange="-1 3"'), "actuator 'elbow_motor' ctrlrange must be symmetric"),
    (lambda s: s.replace(' ctrllimited="true" ctrlrange="-3 3"', ''), "actuator 'elbow_motor' has no ctrlrange"),
])
def test_a_bad_actuator_among_several_is_named(tmp_path, edit, expect):
    path = tmp_path / "arm.xml"
    path.write_text(edit(open(ARM2, encoding="utf-8").read()))
    with pytest.raises(UserError, match=re.escape(expect)) as err:
        plants.load(str(path))
    assert "\n" not in str(err.value)
    r = subprocess.run([sys.executable, "-m", "pirem.train", str(path), "--out", str(tmp_path / "run")],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2 and expect in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_an_analytic_model_with_two_actuators_is_refused(tmp_path):
    text = open(PENDULUM, encoding="utf-8").read().replace(
        "</actuator>", '<motor name="second" joint="hinge" ctrllimited="true" ctrlrange="-1 1"/></actuator>')
    path = tmp_path / "p.xml"
    path.write_text(text)
    with pytest.raises(UserError, match="an analytic approximate model drives one actuator; the model has 2"):
        plants.load(str(path))


def test_a_rollout_records_what_each_actuator_got():
    """Each control is clipped to its own range, and what the rollout records is MuJoCo's ctrl."""
    p = plants.load(ARM2)
    act = policy.controller(_two_output_policy(p), p.task.u_max)
    assert act(p.task.start).shape == (2,)
    tr = plants.rollout(p, act, np.random.default_rng(0))
    assert tr.u.shape == (p.horizon, 2)
    assert np.all(np.abs(tr.u) <= p.task.u_max + 1e-12) and np.ptp(tr.u[:, 0]) > 0 and np.ptp(tr.u[:, 1]) > 0
    seen = []
    big = lambda x: np.array([50.0, -50.0])  # noqa: E731
    data = mujoco.MjData(p.model)
    plants.advance(p.model, data, plants.controls(big(None), p.task.u_max), 1)
    seen.append(np.array(data.ctrl))
    np.testing.assert_array_equal(seen[0], [10.0, -3.0])
    with pytest.raises(ValueError, match="returned 1 controls; the plant has 2 actuators"):
        plants.controls(1.0, p.task.u_max)


def test_the_gymnasium_env_takes_one_action_per_actuator():
    from gymnasium.utils.env_checker import check_env

    import pirem.envs

    env = pirem.envs.make(ARM2)
    assert env.action_space.shape == (2,)
    np.testing.assert_array_equal(env.action_space.high, [10.0, 3.0])
    check_env(env.unwrapped, skip_render_check=True)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([10.0, -3.0]))
    np.testing.assert_array_equal(env.unwrapped.data.ctrl, [10.0, -3.0])


def test_recordings_of_a_two_motor_plant_have_a_column_per_actuator(tmp_path):
    from pirem import record

    p = plants.load(ARM2)
    names = record.record(p, str(tmp_path / "rec"), n=1, seconds=1.0, dt=0.1, seed=0)
    assert record.control_names(p) == ("u_shoulder_motor", "u_elbow_motor")
    rec = recordings.load(os.path.join(tmp_path / "rec", names[0]), p.state_names, record.control_names(p))
    assert rec.u.shape == (11, 2) and np.all(np.abs(rec.u[:-1]) <= 0.4 * p.task.u_max + 1e-9)


def test_the_video_label_names_every_actuators_control():
    from pirem.actuators import control_label

    p = plants.load(ARM2)
    assert control_label(p.model)(np.array([1.5, -0.25])) == "u =  +1.50 N m,  -0.25 N m"


@pytest.mark.slow
def test_pirem_runs_on_a_two_motor_plant_through_the_cli(tmp_path):
    """One PI-REM iteration on the two-motor arm, small settings: pi^a through the derived
    model's differentiable copy, a real rollout of 2 controls per step, the residual GP on inputs
    (x^a, u^a, dx, du) of 2 (4 + 2) = 12 dimensions, and a policy of two outputs."""
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "pirem.train", ARM2, "--max-rollouts", "2", "--out", str(out),
                        "--set", "derived=jax", "--set", "pia.restarts=2", "--set", "pia.iters=20",
                        "--set", "pia.attempts=1", "--set", "improve.iters=20", "--set", "gp.steps=10",
                        "--set", "eval.rollouts=1", "--no-discover", "--quiet", "--no-plots"],
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert 1 <= s["rollouts"] <= 2
    r1 = runs.load_rollout(str(out / "rollouts" / "rollout_01.npz"))
    assert r1["u"].shape == (30, 2) and r1["ua"].shape == (30, 2)
    final = runs.load_policy_file(str(out / "policies" / "final.npz"))
    assert final.targets.shape[1] == 2
    # the video of rollout 1, with the approximate model's ghost under the same two-output policy
    video = tmp_path / "r1.gif"
    r = subprocess.run([sys.executable, "-m", "pirem.render", str(out), "--rollout", "1", "--out", str(video),
                        "--gif", "--size", "160x120", "--fps", "5"], capture_output=True, text=True, cwd=ROOT,
                       timeout=300, env={**os.environ, "MUJOCO_GL": "egl"})
    assert r.returncode == 0, r.stderr[-2000:]
    assert video.stat().st_size > 1000
