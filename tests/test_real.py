"""The real system behind an interface (pirem.episode, pirem.real): the driver's line protocol
against MuJoCo stepped in-process, Gymnasium's Pendulum-v1 through its state map against its own
equations written out here, the faults at the boundary, and bad input (one line, exit 2,
nothing written)."""
import os
import subprocess
import sys

import numpy as np
import pytest

from pirem import episode, plant as plants, real, taskfile
from pirem.errors import UserError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAULTY = os.path.join(ROOT, "tests", "support", "faulty_driver.py")
PENDULUM = os.path.join(ROOT, "models", "pendulum_wall.xml")
GYM_TASK = os.path.join(ROOT, "models", "pendulum_v1.toml")


def driver(mode="ok", at=0, plant=PENDULUM):
    return f"driver:{sys.executable} {FAULTY} {plant} {mode} {at}"


def bang(p):
    return lambda x: p.task.u_max * np.sign(x[1] + 1e-3)


def test_driver_rollout_is_the_mjcf_rollout():
    """The same policy and noise through the line protocol give MuJoCo's own rollout, bit for bit
    (the example driver steps the same Simulation; JSON carries float64 exactly)."""
    p = plants.load(PENDULUM)
    system = real.open_system(p, driver(), 0)
    try:
        for x0 in (None, np.array([0.3, -1.0])):
            a = episode.run(system, p.task, p.state_names, bang(p), np.random.default_rng(4), p.horizon, x0)
            b = plants.rollout(p, bang(p), np.random.default_rng(4), x0=x0)
            assert a.status == b.status == "ok"
            for f in ("t", "x_true", "x_meas", "u"):
                np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
            assert a.qpos.shape == (0, 0)
    finally:
        real.close(system)


def gym_reference(x0, u, n, dt=0.05, g=10.0, m=1.0, ell=1.0):
    """Pendulum-v1's step (its documentation's equations: semi-implicit Euler, speed clipped to 8)
    in pirem's convention theta = theta_gym + pi."""
    th, thd, out = x0[0] - np.pi, x0[1], [np.array(x0)]
    for _ in range(n):
        thd = np.clip(thd + (3 * g / (2 * ell) * np.sin(th) + 3.0 / (m * ell ** 2) * u) * dt, -8, 8)
        th = th + thd * dt
        out.append(np.array([th + np.pi, thd]))
    return np.array(out)


def test_gym_pendulum_through_its_state_map():
    """Placed at x0 and driven, Pendulum-v1 read through models/pendulum_v1.toml's state map is its
    own equations (to float32 rounding of the observation), with theta unwrapped through +-pi; and
    the analytic pendulum with the file's constants agrees with it over one period to O(dt^2)."""
    p = plants.load(GYM_TASK)
    assert p.model is None and p.task.u_max.tolist() == [2.0]
    system = real.open_system(p, real.spec_for(p, None), 0)
    for x0, u in ((np.array([0.3, -0.5]), 1.5), (np.array([np.pi - 0.2, 6.0]), 2.0)):
        tr = episode.run(system, p.task, p.state_names, lambda x: np.array([u]), np.random.default_rng(0), 30, x0,
                         noise=False)
        ref = gym_reference(x0, u, 30)
        assert tr.status == "ok"
        np.testing.assert_allclose(tr.x_true, ref, atol=2e-5)
    assert tr.x_true[-1, 0] > np.pi + 1.0   # went over the top: unwrapped, not folded back to -pi
    from pirem import system as systems

    sim = systems.for_plant(p, 0.01)
    for x in (np.array([0.0, 0.0]), np.array([1.0, 2.0]), np.array([3.0, -4.0])):
        step = np.asarray(sim.step(x, np.array([1.0])))
        ref = gym_reference(x, 1.0, 1)[-1]
        assert np.max(np.abs(step - ref)) < 0.05 * (1 + np.abs(x[1]))   # Euler vs RK4 over 0.05 s


class Scripted:
    """A system for the fault tests: steps x += 0.1 u, and raises or returns what the script says."""

    exact = False

    def __init__(self, script=None):
        self.script, self.k, self.stops = script or {}, 0, 0

    def reset(self, x0):
        self.x, self.k = np.array(x0, float), 0
        return self.x

    def step(self, u):
        self.k += 1
        what = self.script.get(self.k)
        if what == "fault":
            raise episode.Fault("no reply within 1.5 s")
        if what == "ctrl-c":
            raise KeyboardInterrupt
        self.x = self.x + 0.1 * np.r_[u, u] if what != "nan" else np.array([np.nan, 0.0])
        return self.x, 0.1 * self.k

    def stop(self):
        self.stops += 1

    def trace(self):
        return np.zeros((0, 0))


def scripted_task(**bounds):
    from pirem.task import Task

    return Task("pendulum", np.zeros(2), np.ones(2), 0.1, 1.0, np.array(0.5), np.zeros(2), {"theta": 0.1},
                np.array([1.0]), {}, bounds)


@pytest.mark.parametrize("script, bounds, status, n", [
    ({}, {}, "ok", 11),
    ({4: "fault"}, {}, "fault: no reply", 4),
    ({3: "nan"}, {}, "state diverged", 3),
    ({}, {"theta": 0.45}, episode.BOUNDS, 5),
])
def test_a_rollout_ends_at_a_fault_a_nan_or_a_bound(script, bounds, status, n):
    """Each ends the rollout where it happens, with zero command (stop) and the reason recorded;
    the command side clips every control to u_max."""
    s = Scripted(script)
    tr = episode.run(s, scripted_task(**bounds), ("theta", "theta_dot"), lambda x: np.array([5.0]),
                     np.random.default_rng(0), 10)
    assert tr.status.startswith(status) and len(tr.x_true) == n and len(tr.u) == n - 1
    assert s.stops == 1 and np.all(tr.u == 1.0)
    assert episode.learnable(tr.status) == (status in ("ok", episode.BOUNDS))


def test_ctrl_c_stops_the_system_and_keeps_the_partial_rollout():
    s = Scripted({6: "ctrl-c"})
    with pytest.raises(episode.Interrupted) as err:
        episode.run(s, scripted_task(), ("theta", "theta_dot"), lambda x: np.array([0.5]), np.random.default_rng(0), 10)
    assert s.stops == 1 and len(err.value.traj.x_true) == 6 and err.value.traj.status.startswith("interrupted")


def write_task(tmp_path, drop=None, **real_table):
    text = open(GYM_TASK).read().replace('draw = "draw/', f'draw = "{os.path.dirname(GYM_TASK)}/draw/')
    if drop:
        text = "\n".join(ln for ln in text.splitlines() if not ln.startswith(f"{drop} ="))
    for old, new in real_table.items():
        text = text.replace(old, new)
    f = tmp_path / "task.toml"
    f.write_text(text)
    return str(f)


def train(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "pirem.train", *map(str, args), "--quiet", "--no-plots"],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)


@pytest.mark.parametrize("case, want", [
    ("unknown-env", "--real gymnasium:Pendulum-v9"),
    ("state-map", "the state map does not fit the observation"),
    ("missing-field", "task field 'horizon_s' is missing"),
    ("garbage", "not JSON"),
    ("wrong-state", "the driver does not fit the task"),
    ("dead-driver", "exited with status"),
])
def test_bad_real_systems_are_one_line_and_write_nothing(tmp_path, case, want):
    out = tmp_path / "run"
    args = {"unknown-env": lambda: [write_task(tmp_path), "--real", "gymnasium:Pendulum-v9"],
            "state-map": lambda: [write_task(tmp_path, **{'theta_dot = "obs[2]"': 'theta_dot = "obs[3]"'})],
            "missing-field": lambda: [write_task(tmp_path, drop="horizon_s")],
            "garbage": lambda: [PENDULUM, "--real", driver("garbage")],
            "wrong-state": lambda: [PENDULUM, "--real", driver("wrong-state")],
            "dead-driver": lambda: [PENDULUM, "--real", f"driver:{sys.executable} -c 'import sys; sys.exit(5)'"]}[case]()
    r = train(*args, "--out", out)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and want in lines[0] and "Traceback" not in r.stderr, r.stderr
    assert not out.exists()


def test_task_file_fields_are_checked(tmp_path):
    with pytest.raises(UserError, match=r"\[constants\] lacks g"):
        taskfile.load(write_task(tmp_path, **{"g = 10.0": ""}))
    with pytest.raises(UserError, match="unknown approximate model 'pendulumm'"):
        taskfile.load(write_task(tmp_path, **{'approx = "pendulum"': 'approx = "pendulumm"'}))
    with pytest.raises(UserError, match="u_max"):
        taskfile.load(write_task(tmp_path, **{"u_max = [2.0]": "u_max = [-2.0]"}))
    p = plants.load(write_task(tmp_path, **{"u_max = [2.0]": "u_max = [3.0]"}))
    with pytest.raises(UserError, match="exceeds the action space"):
        real.open_system(p, "gymnasium:Pendulum-v1", 0)
    p = plants.load(write_task(tmp_path, **{'system = "gymnasium:Pendulum-v1"': "", "draw =": "# draw ="}))
    with pytest.raises(UserError, match="has no system of its own"):
        real.spec_for(p, None)
    assert p.drawing is None
    with pytest.raises(UserError, match="task field 'draw'"):
        taskfile.load(write_task(tmp_path, **{"draw = \"": "draw = \"nowhere/"}))


def test_a_task_file_draws_its_system_with_an_mjcf():
    """models/pendulum_v1.toml's draw file: the rod posed at theta (0 hanging, pi upright)."""
    p = plants.load(GYM_TASK)
    assert p.model is None and p.drawing is not None
    import dataclasses

    drawn = dataclasses.replace(p, model=p.drawing)
    np.testing.assert_allclose(drawn.posed(np.array([[0.0, 0.0], [np.pi, 1.0]]))[:, 0], [0.0, np.pi])


def test_record_from_a_real_system(tmp_path):
    """pirem.record --real writes the diagnosis's recordings from the system (here Pendulum-v1,
    the task file's default), at the task's control period, and pirem.diagnose reads them."""
    from pirem import record, recordings

    p = plants.load(GYM_TASK)
    system = real.open_system(p, real.spec_for(p, None), 0)
    files = record.record(p, str(tmp_path / "recs"), n=2, seconds=1.0, noise=0.0, system=system)
    recs = [recordings.load(f, p.state_names) for f in files]
    assert len(recs) == 2
    for r in recs:
        assert len(r.t) == 21 and np.allclose(np.diff(r.t), 0.05)
        ref = gym_reference(r.x[0], r.u[0], 1)[-1]    # the first step under the recorded first control
        np.testing.assert_allclose(r.x[1], ref, atol=2e-5)


@pytest.mark.parametrize("mode, status", [("stale", "fault: no reply within 1.5 s"), ("nan", "state diverged")])
def test_a_silent_or_nan_driver_ends_the_rollout(mode, status):
    """A driver that stops answering at step 5 (the reply timeout: 1 s + 5 control periods) or
    answers NaN: the rollout ends there with the reason, and the session still closes."""
    import time

    p = plants.load(PENDULUM)
    system = real.open_system(p, driver(mode, 5), 0)
    try:
        t0 = time.monotonic()
        tr = episode.run(system, p.task, p.state_names, bang(p), np.random.default_rng(0), p.horizon)
        assert tr.status.startswith(status) and len(tr.x_true) == 5, tr.status
        assert time.monotonic() - t0 < 10
    finally:
        real.close(system)


def test_a_users_factory_is_a_real_system(tmp_path):
    """--real MODULE:FACTORY with [real] make's keyword arguments (here Pendulum-v1 at g = 12 from
    tests/support/factories.py): the rollout through the state map is that environment's."""
    task = write_task(tmp_path, **{'system = "gymnasium:Pendulum-v1"':
                                   'system = "support.factories:heavy_pendulum"\nmake = { g = 12.0 }'})
    p = plants.load(task)
    system = real.open_system(p, real.spec_for(p, None), 0)
    x0 = np.array([np.pi - 0.3, 0.0])
    tr = episode.run(system, p.task, p.state_names, lambda x: np.array([0.0]), np.random.default_rng(0), 10, x0,
                     noise=False)
    np.testing.assert_allclose(tr.x_true, gym_reference(x0, 0.0, 10, g=12.0), atol=2e-5)
    assert np.abs(tr.x_true - gym_reference(x0, 0.0, 10, g=10.0)).max() > 1e-2
    with pytest.raises(UserError, match="no factory 'nope' in module 'support.factories'"):
        real.open_system(p, "support.factories:nope", 0)
