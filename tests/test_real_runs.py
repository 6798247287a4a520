"""Whole runs on real systems behind the interface: a driver that dies mid-rollout, Ctrl-C and
SIGKILL of pirem.train during a paced rollout (each resumed to a solved run whose rollouts are the
MJCF route's), and the shipped Pendulum-v1 task through Gymnasium."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytestmark = pytest.mark.slow   # end-to-end checks (pytest -m "not slow" skips them)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAULTY = os.path.join(ROOT, "tests", "support", "faulty_driver.py")
PLANT = "models/pendulum_wall.xml"
FAST = ["--set", "replan.restarts=4,2,2", "--set", "replan.iters=50,50,50", "--set", "pia.iters=40",
        "--set", "pia.restarts=2", "--set", "pia.starts=2", "--set", "replan.starts=2",
        "--set", "replan.polish_starts=4", "--set", "replan.polish_iters=50", "--set", "improve.iters=20",
        "--set", "gp.steps=10", "--set", "eval.rollouts=2", "--quiet", "--no-plots", "--seed", "0"]
ENV = dict(os.environ, PYTHONUNBUFFERED="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))


def train(*args, timeout=400):
    return subprocess.run([sys.executable, "-m", "pirem.train", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=ENV)


def x_true(run, n):
    with np.load(os.path.join(run, "rollouts", f"rollout_{n:02d}.npz")) as z:
        return np.array(z["x_true"])


@pytest.fixture(scope="module")
def mjcf_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("mjcf") / "run"
    r = train(PLANT, *FAST, "--out", out)
    assert r.returncode == 0, r.stderr
    return str(out)


def test_a_driver_that_dies_mid_rollout_resumes_to_the_same_run(tmp_path, mjcf_run):
    once, out = tmp_path / "died", tmp_path / "run"
    real = f"driver:{sys.executable} {FAULTY} {PLANT} die 15 {once}"
    r = train(PLANT, *FAST, "--out", out, "--real", real)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "exited with status 3 (driver: motor controller lost power)" \
        in lines[0] and "--resume" in lines[0], r.stderr
    with np.load(out / "rollouts" / "partial_01.npz") as z:
        assert len(z["x_true"]) == 15 and str(z["status"]).startswith("fault")
    assert not (out / "rollouts" / "rollout_01.npz").exists()
    r = train("--resume", out, "--quiet", "--no-plots")
    assert r.returncode == 0 and "solved" in r.stdout, r.stdout + r.stderr
    s = json.load(open(out / "summary.json"))
    m = json.load(open(os.path.join(mjcf_run, "summary.json")))
    assert s["solved"] and s["rollouts"] == m["rollouts"] and s["real"] == real
    for n in range(1, s["rollouts"] + 1):
        np.testing.assert_array_equal(x_true(out, n), x_true(mjcf_run, n))


def _ctrl_c_as_at_a_terminal():
    """In the child before it execs: SIGINT at its default, as at a terminal. A test run started
    in the background (``nohup``, ``&`` without job control, some CI runners) passes SIGINT on as
    ignored, and a Python started so keeps ignoring it: Ctrl-C would then not reach the run."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL])
def test_ctrl_c_or_a_kill_during_a_paced_rollout_resumes(tmp_path, mjcf_run, sig):
    """Ctrl-C: the system is stopped, the partial rollout kept, one line, exit 130. SIGKILL: the
    driver sees its stdin close and exits. Either way --resume finishes the same run."""
    out = tmp_path / "run"
    real = f"driver:{sys.executable} -m pirem.drivers.mjcf {PLANT} --pace 1"
    proc = subprocess.Popen([sys.executable, "-m", "pirem.train", PLANT, *FAST, "--out", str(out), "--real", real],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=ENV,
                            preexec_fn=_ctrl_c_as_at_a_terminal)
    for line in proc.stdout:
        if "pi^a found" in line:
            break
    time.sleep(2.0)   # half-way through the first rollout (4 s at real time), after its policy compiled
    proc.send_signal(sig)
    rc, err = proc.wait(timeout=60), proc.stderr.read()
    if sig == signal.SIGINT:
        assert rc == 130 and "interrupted during real rollout 1" in err and "Traceback" not in err, err
        with np.load(out / "rollouts" / "partial_01.npz") as z:
            assert 0 < len(z["x_true"]) < 81 and str(z["status"]).startswith("interrupted")
    time.sleep(1.0)
    left = subprocess.run(["pgrep", "-f", f"pirem.drivers.mjcf {PLANT} --pace 1"], capture_output=True, text=True)
    assert left.stdout.strip() == "", "the driver outlived pirem.train"
    r = train("--resume", out, "--quiet", "--no-plots")
    assert r.returncode == 0 and "solved" in r.stdout, r.stdout + r.stderr
    for n in range(1, json.load(open(out / "summary.json"))["rollouts"] + 1):
        np.testing.assert_array_equal(x_true(out, n), x_true(mjcf_run, n))


def test_pendulum_v1_from_its_task_file(tmp_path):
    """The shipped command: Gymnasium's Pendulum-v1 (not MuJoCo) with the analytic pendulum."""
    out = tmp_path / "run"
    r = train("models/pendulum_v1.toml", "--seed", "0", "--quiet", "--no-plots", "--out", out, "--video")
    assert r.returncode == 0 and "solved in" in r.stdout, r.stdout + r.stderr
    s = json.load(open(out / "summary.json"))
    assert s["solved"] and s["rollouts"] <= 3 and s["real"] == "gymnasium:Pendulum-v1"
    assert "<video" in open(out / "index.html").read()   # drawn by the task file's draw MJCF
