"""The train CLI end to end (a short smoke run) and its answers to bad input."""
import json
import os
import subprocess
import sys

import pytest

FAST = ["--set", "replan_restarts=4,2,2", "--set", "replan_iters=50,50,50", "--set", "pia_iters=40", "--set", "pia_restarts=2", "--set", "pia_starts=2", "--set", "replan_starts=2", "--set", "replan_polish_starts=4", "--set", "replan_polish_iters=50",
        "--set", "policy_iters=20", "--set", "gp_steps=10", "--set", "eval_rollouts=2", "--quiet"]


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "pirem.train", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@pytest.mark.slow
def test_smoke_run_writes_a_complete_run_directory(tmp_path):
    out = tmp_path / "smoke-run-video"
    r = run_cli("models/pendulum_wall.xml", "--max-rollouts", "2", "--out", str(out), "--video", *FAST)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "rollout 1:" in r.stdout and "run directory:" in r.stdout
    summary = json.loads((out / "summary.json").read_text())
    for key in ("solved", "rollouts", "real_experience_s", "simulation_time_s", "learning_time_s",
                "wall_time_s", "method", "plant", "seed", "eval_success_rate"):
        assert key in summary
    assert 1 <= summary["rollouts"] <= 2
    assert summary["real_experience_s"] == pytest.approx(4.0 * summary["rollouts"])
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [row["rollout"] for row in rows] == list(range(1, summary["rollouts"] + 1))
    config = json.loads((out / "config.json").read_text())
    assert config["config"]["improve"]["iters"] == 20 and "code_version" in config
    assert (out / "rollouts" / "rollout_01.npz").exists()
    assert (out / "policies" / "final.npz").exists()
    assert (out / "plots" / "residual_prediction_last.png").stat().st_size > 1000
    assert (out / "plots" / "expected_return.png").stat().st_size > 1000
    # --video: the final rollout rendered to render/<run-name>/rollout_NN.mp4
    video = os.path.join(ROOT, "render", out.name, f"rollout_{summary['rollouts']:02d}.mp4")
    try:
        assert os.path.getsize(video) > 10_000 and f"wrote render/{out.name}/" in r.stdout
    finally:
        if os.path.exists(video):
            os.remove(video)
            os.rmdir(os.path.dirname(video))


NO_TASK = """<mujoco><worldbody><body><joint name="hinge" type="hinge" axis="0 1 0"/>
<geom type="capsule" fromto="0 0 0 0 0 -1" size="0.03"/></body></worldbody>
<actuator><motor joint="hinge" ctrlrange="-5 5"/></actuator></mujoco>"""


def _with_task(approx="pendulum", extra_tendon="", extra_custom=""):
    return f"""<mujoco><option timestep="0.0005" integrator="RK4"/>
<custom><text name="pirem.approx" data="{approx}"/><text name="pirem.success" data="theta:0.2"/>
<numeric name="pirem.start" data="0 0"/><numeric name="pirem.goal" data="3.14159 0"/>
<numeric name="pirem.ctrl_dt" data="0.1"/><numeric name="pirem.horizon_s" data="4"/>
<numeric name="pirem.cost_width" data="0.5"/><numeric name="pirem.noise_std" data="0.01 0.01"/>{extra_custom}</custom>
<worldbody><camera name="side" pos="0 -4 1" xyaxes="1 0 0 0 0 1"/>
<body><joint name="hinge" type="hinge" axis="0 1 0" damping="0.01"/>
<inertial pos="0 0 -0.5" mass="1" diaginertia="0.0833 0.0833 1e-6"/>
<geom type="capsule" fromto="0 0 0 0 0 -1" size="0.03"/></body></worldbody>{extra_tendon}
<actuator><motor joint="hinge" ctrllimited="true" ctrlrange="-5 5"/></actuator></mujoco>"""


@pytest.mark.parametrize("name,content,expect", [
    ("missing", None, "no such file"),
    ("malformed.xml", "<mujoco><worldbody><body></mujoco>", "not a valid MJCF"),
    ("notask.xml", NO_TASK, "no task"),
    ("unknown.xml", _with_task(approx="quadrotor"), "unknown approximate model 'quadrotor'"),
    ("nocamera.xml", _with_task().replace('<camera name="side" pos="0 -4 1" xyaxes="1 0 0 0 0 1"/>', ""),
     "has no camera"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, name, content, expect):
    path = tmp_path / name
    if content is not None:
        path.write_text(content)
    out = tmp_path / "out"
    r = run_cli(str(path), "--out", str(out), timeout=120)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0] and "Traceback" not in r.stderr
    assert not out.exists()


def test_bad_override_is_one_line_and_exit_2(tmp_path):
    r = run_cli("models/pendulum_wall.xml", "--set", "policy_iters=many", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "policy_iters" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_plant_that_returns_nan_is_one_line_and_exit_2(tmp_path):
    """A tether far too stiff for the timestep: MuJoCo's state explodes in the
    first rollout; the rollout is recorded with its reason and the CLI says so."""
    stiff = """<tendon><fixed name="tether" stiffness="1e12" springlength="-1e6 0"><joint joint="hinge" coef="1"/></fixed></tendon>"""
    path = tmp_path / "exploding.xml"
    path.write_text(_with_task(extra_tendon=stiff))
    out = tmp_path / "out"
    r = run_cli(str(path), "--out", str(out), *FAST)
    assert r.returncode == 2, (r.stdout, r.stderr[-2000:])
    last = r.stderr.strip().splitlines()[-1]
    assert "diverged" in last and "exploding.xml" in last and "Traceback" not in r.stderr
    row = json.loads((out / "metrics.jsonl").read_text().splitlines()[0])
    assert row["status"].startswith("state diverged")
    assert not (out / "summary.json").exists()


def test_unknown_method_is_one_line_listing_the_valid_ones(tmp_path):
    r = run_cli("models/pendulum_wall.xml", "--method", "ddpg", "--out", str(tmp_path / "o"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown method; valid: pirem, pilco, pilco+pia" in lines[0]
    assert not (tmp_path / "o").exists()


@pytest.mark.slow
@pytest.mark.parametrize("method", ["pilco", "pilco+pia"])
def test_baseline_smoke_run(tmp_path, method):
    """The baselines go through the same loop: their first rollout is random controls
    (pilco) or pi^a (pilco+pia), then a full-dynamics GP with inputs (x, u)."""
    out = tmp_path / "run"
    r = run_cli("models/pendulum_wall.xml", "--method", method, "--max-rollouts", "2", "--out", str(out),
                "--no-plots", *FAST)
    assert r.returncode == 0, r.stderr[-2000:]
    first = "random controls" if method == "pilco" else "pi^a"
    assert "rollout 1: " in r.stdout and f"[{first}]" in r.stdout
    s = json.loads((out / "summary.json").read_text())
    assert s["method"] == method
    assert (s["simulation_time_s"] == 0.0) == (method == "pilco")
    import numpy as np
    if s["rollouts"] == 2:
        r2 = np.load(out / "rollouts" / "rollout_02.npz")
        assert r2["pred_x_mean"].shape == r2["x_true"].shape and r2["pred_mean"].size == 0


def test_every_missing_item_of_the_contract_is_one_line(tmp_path):
    """An MJCF that lacks several things the contract needs: one line per missing item, each
    naming the element and the fix, exit 2, no run directory."""
    xml = (_with_task()
           .replace('<numeric name="pirem.ctrl_dt" data="0.1"/>', "")
           .replace('<numeric name="pirem.noise_std" data="0.01 0.01"/>', "")
           .replace('<camera name="side" pos="0 -4 1" xyaxes="1 0 0 0 0 1"/>', "")
           .replace('ctrllimited="true" ctrlrange="-5 5"', "")
           .replace('joint name="hinge"', 'joint name="elbow"').replace('motor joint="hinge"', 'motor joint="elbow"'))
    path = tmp_path / "many.xml"
    path.write_text(xml)
    r = run_cli(str(path), "--out", str(tmp_path / "out"), timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    expect = ['<numeric name="pirem.ctrl_dt"> is missing; add it to <custom>',
              '<numeric name="pirem.noise_std"> is missing; add it to <custom>',
              "has no camera", "has no ctrlrange; add ctrlrange=", "needs a joint named 'hinge'"]
    assert len(lines) == len(expect), lines
    for line, e in zip(lines, expect):
        assert line.startswith(f"error: {path}: ") and e in line, (line, e)
    assert not (tmp_path / "out").exists()
