"""The diagnosis on robots as people have them (issue 34): MuJoCo's actuators as they are (position
servos), physical bounds, residual analysis, logs with extra columns and still joints, limits."""
import os

import mujoco
import numpy as np
import pytest

from pirem import diagnose, record, recordings
from pirem.diagnose import residuals, screen
from pirem.diagnose.problem import Transitions, transitions
from pirem.diagnose.selection import Spec
from pirem.effects import corrected_mjmodel, from_params
from pirem.errors import UserError

SERVO2 = """<mujoco model="servo2"><compiler angle="radian"/><option timestep="0.002"/>
  <worldbody><body name="upper"><joint name="shoulder" type="hinge" axis="0 1 0" damping="0.05" range="-3 3"/>
    <geom type="capsule" fromto="0 0 0 0 0 -0.4" size="0.025" mass="1.0"/>
    <body name="fore" pos="0 0 -0.4"><joint name="elbow" type="hinge" axis="0 1 0" damping="0.03" range="-3 3"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.35" size="0.02" mass="0.6"/></body></body></worldbody>
  <actuator><position name="s1" joint="shoulder" kp="30" kv="1" ctrlrange="-1.5 1.5" {force}/>
    <position name="s2" joint="elbow" kp="10" kv="0.3" ctrlrange="-1.5 1.5"/></actuator></mujoco>"""


def _servo2(tmp_path, force=""):
    path = tmp_path / "servo2.xml"
    path.write_text(SERVO2.format(force=force))
    return str(path)


def _late(tau: float, a: int):
    """A command path that hands actuator a the command current tau s ago."""
    return record.late_commands({a: tau})


def _diagnose(path, tmp_path, mj=None, command=None, n=3):
    record.record_model(path, str(tmp_path / "train"), n=n, seconds=5, noise=0.002, seed=1, mj=mj,
                        command=command() if command else None)
    record.record_model(path, str(tmp_path / "test"), n=1, seconds=5, noise=0.002, seed=2, mj=mj, prefix="test",
                        command=command() if command else None)
    prob = diagnose.resolve_approx(path)
    load = lambda d: recordings.load_dir(str(tmp_path / d), prob.model.state_names, d, prob.controls,  # noqa: E731
                                         prob.still_values)
    return prob, diagnose.diagnose(prob, load("train"), load("test"), log=lambda *a: None, with_gp=False).report


def test_two_late_servos_are_both_found(tmp_path):
    """Two servo latencies (20 and 30 ms): each effect's drop-one evidence refits the other, a
    delay with no coefficient (the exact residual around the refined model,
    ``uncertainty.exact_evidence``), and both stay, each within 10 %."""
    path = _servo2(tmp_path)
    prob, rep = _diagnose(path, tmp_path, command=lambda: record.late_commands({0: 0.02, 1: 0.03}))
    found = {e["actuator"]: e["params"]["delay_s"] for e in rep["effects"] if e["effect"] == "actuator_delay"}
    assert set(found) == {"s1", "s2"}, rep["effects"]
    assert abs(found["s1"] - 0.02) < 0.002 and abs(found["s2"] - 0.03) < 0.003, found
    assert all(e["evidence"]["bic_gain_drop_one"] > 0 for e in rep["effects"])


def test_a_servos_late_command_is_a_delay_not_damping(tmp_path):
    """A 20 ms latency on a position servo (force kp (c - q) - kv q_dot): the diagnosis hands the
    delayed ctrl to MuJoCo's own actuator law, so the latency is found as a delay of that
    actuator (within 10 %), not as a damping of about kp x delay on its joint."""
    path = _servo2(tmp_path)
    prob, rep = _diagnose(path, tmp_path, command=lambda: _late(0.02, 0))
    assert prob.actuator("s1").law == "position" and prob.control_unit("s1") == "rad"
    top = rep["effects"][0]
    assert (top["effect"], top["actuator"]) == ("actuator_delay", "s1"), rep["effects"]
    assert abs(top["params"]["delay_s"] - 0.02) < 0.002
    assert not any(e["effect"] == "viscous_damping" for e in rep["effects"])
    assert rep["fit"]["after"] < 0.2 * rep["fit"]["before"]


def test_a_servos_gain_changes_its_gain_not_its_feedback(tmp_path):
    """A servo whose command arrives scaled by 0.75 (gainprm x 0.75, biasprm -kp q - kv q_dot as
    it was): found as that actuator's gain; the MJCF change scales gainprm and keeps biasprm, and
    the corrected MjModel steps like the real one (to 1e-9)."""
    path = _servo2(tmp_path)
    real = mujoco.MjModel.from_xml_path(path)
    real.actuator_gainprm[1, 0] *= 0.75
    prob, rep = _diagnose(path, tmp_path, mj=real)
    top = rep["effects"][0]
    assert (top["effect"], top["actuator"]) == ("actuator_gain", "s2"), rep["effects"]
    assert abs(top["params"]["gain"] - 0.75) < 0.02
    assert 'biasprm="0 -10 -0.3"' in top["mjcf"] and "gainprm=" in top["mjcf"]
    fixed = corrected_mjmodel(prob.mj, [from_params("actuator_gain", "elbow", {"gain": 0.75}, "s2")])
    assert np.array_equal(fixed.actuator_gainprm[1], real.actuator_gainprm[1])
    assert np.array_equal(fixed.actuator_biasprm[1], real.actuator_biasprm[1])


def test_actuators_the_recordings_cannot_drive_are_refused_by_name(tmp_path):
    for act, why in (('<general name="f" joint="j" dyntype="integrator"/>', "dyntype integrator"),
                     ('<muscle name="f" joint="j" lengthrange="0.1 1"/>', "dyntype muscle")):
        path = tmp_path / "m.xml"
        path.write_text(f'<mujoco><worldbody><body><joint name="j" type="hinge" axis="0 1 0"/>'
                        f'<geom size="0.1" mass="1"/></body></worldbody><actuator>{act}</actuator></mujoco>')
        with pytest.raises(UserError, match=f"actuator 'f' has {why}"):
            diagnose.resolve_approx(str(path))


def test_a_filtered_servos_activation_is_rebuilt_from_the_commands(tmp_path):
    """Position servos with a first-order filter (``timeconst``: an activation state the recordings
    do not carry): rebuilt from the commands, the model explains its own recordings (nothing named,
    no residual structure) and finds 0.1 extra damping on the elbow (within 3 %)."""
    path = tmp_path / "servo2f.xml"
    path.write_text(SERVO2.format(force="").replace('ctrlrange="-1.5 1.5" />', 'ctrlrange="-1.5 1.5" timeconst="0.05"/>')
                    .replace('kv="0.3" ctrlrange="-1.5 1.5"/>', 'kv="0.3" ctrlrange="-1.5 1.5" timeconst="0.03"/>'))
    real = mujoco.MjModel.from_xml_path(str(path))
    assert real.na == 2
    prob, rep = _diagnose(str(path), tmp_path / "null", mj=real)
    assert rep["effects"] == [] and not [u for u in rep["unexplained"] if u.get("test")], rep["unexplained"]
    assert rep["excluded"]["activation_settling"]["transitions"] > 0
    real.dof_damping[1] += 0.1
    prob, rep = _diagnose(str(path), tmp_path / "damped", mj=real)
    top = rep["effects"][0]
    assert (top["effect"], top["joint"]) == ("viscous_damping", "elbow") and abs(top["params"]["coefficient"] - 0.1) < 0.003


def test_force_limited_samples_are_left_out_and_a_recording_at_the_limit_throughout_is_refused(tmp_path):
    """A servo with a forcerange the excitation reaches: those transitions are counted and left out;
    with a forcerange so small that the servo sits at it throughout, one line naming the recording."""
    path = _servo2(tmp_path, 'forcelimited="true" forcerange="-6 6"')
    prob, rep = _diagnose(path, tmp_path)
    ex = rep["excluded"]["force_limit:s1"]
    assert 0 < ex["transitions"] < ex["of"] and rep["effects"] == []
    tight = _servo2(tmp_path / "..", 'forcelimited="true" forcerange="-0.01 0.01"')
    prob = diagnose.resolve_approx(tight)
    record.record_model(tight, str(tmp_path / "tight"), n=1, seconds=2, noise=0.0, seed=1)
    recs = recordings.load_dir(str(tmp_path / "tight"), prob.model.state_names, "t", prob.controls)
    with pytest.raises(UserError, match="traj_000.csv: actuator s1 is at its force limit"):
        screen.usable(prob, transitions(prob, recs), [r.name for r in recs])


def test_extra_columns_are_ignored_and_a_still_joints_columns_are_optional(tmp_path):
    """A recording with a measured torque column and without the elbow's columns (a joint that
    never moves): loaded, the extra column listed, the elbow filled at rest and found still."""
    path = _servo2(tmp_path)
    prob = diagnose.resolve_approx(path)
    t = np.arange(60) * 0.02
    x = np.zeros((60, 4))
    x[:, 0] = 0.3 * np.sin(t)
    x[:, 1] = 0.3 * np.cos(t)
    f = tmp_path / "r.csv"
    rows = ["t,shoulder,shoulder_dot,u_s1,u_s2,tau_measured"]
    rows += [f"{t[k]},{x[k, 0]},{x[k, 1]},0.1,0,{k}" for k in range(60)]
    f.write_text("\n".join(rows) + "\n")
    rec = recordings.load(str(f), prob.model.state_names, prob.controls, prob.still_values)
    assert rec.extra == ("tau_measured",) and rec.missing == ("elbow", "elbow_dot")
    assert np.all(rec.x[:, 2:] == 0.0)
    assert diagnose.problem.still_joints(prob, [rec]) == frozenset({"elbow"})
    with pytest.raises(UserError, match="has shoulder but not shoulder_dot"):
        (tmp_path / "bad.csv").write_text("t,shoulder,u_s1,u_s2\n0,0,0,0\n")
        recordings.load(str(tmp_path / "bad.csv"), prob.model.state_names, prob.controls, prob.still_values)


def test_a_constants_value_stays_non_negative_in_the_linear_fit():
    assert Spec("parameter", "j", param="b.armature", nominal=0.0).lower_bounds() == [0.0]
    assert Spec("parameter", "j", param="b.mass", nominal=1.5).lower_bounds() == [-1.5]
    assert Spec("viscous_damping", "j").lower_bounds() == [0.0]


def _fake(prob, e: np.ndarray, u=None, n_traj: int = 4):
    n = len(e)
    traj = np.repeat(np.arange(n_traj), n // n_traj)
    z = np.zeros((n, 2))
    u = np.zeros(n) if u is None else u
    return Transitions(traj, np.arange(n) * 0.02, np.full(n, 0.02), z, z, u, z, None, z, None, None)


def test_ljung_box_is_chi2_for_the_noise_of_a_perfect_model_and_flags_a_sine():
    """Monte Carlo: the one-step residual of a perfect model, n_{k+1} - n_k (lag-1 correlation
    -0.5), gives Q over lags 2-20 with the chi^2(19) mean (19 +- 1.5 over 200 draws; without
    Bartlett's factor 1.5 times that), and against a piecewise-constant input independent of
    it, a cross-correlation Q with the chi^2(21) mean (21 +- 2); nothing is flagged at the P_MIN
    level in 200 draws. The same noise plus a 0.4 Hz sine of 0.3 noise standard deviations is
    flagged, at that frequency (to one periodogram bin)."""
    prob = diagnose.resolve_approx("pendulum")
    rng = np.random.default_rng(0)
    qs, qc, flagged = [], [], 0
    for _ in range(200):
        noise = rng.standard_normal(4001)
        e = np.diff(noise)[:4000]
        u = np.repeat(rng.uniform(-1, 1, 400), 10)
        entry = residuals.analysis(prob, _fake(prob, e, u), e[:, None])[0]
        qs.append(entry["ljung_box_q"])
        qc.append(entry["cross"]["u"]["q"])
        flagged += "structure" in entry
    assert abs(np.mean(qs) - 19.0) < 1.5 and flagged == 0, (np.mean(qs), flagged)
    assert 5.0 < np.mean(qc) < 21.0 + 2.0, np.mean(qc)
    white = []   # against a white input the factor is 1: the chi^2(21) mean
    for _ in range(100):
        e = np.diff(rng.standard_normal(4001))[:4000]
        white.append(residuals.analysis(prob, _fake(prob, e, rng.standard_normal(4000)), e[:, None])[0]["cross"]["u"]["q"])
    assert abs(np.mean(white) - 21.0) < 2.0, np.mean(white)
    t = np.arange(4000) * 0.02
    e = np.diff(rng.standard_normal(4001)) + 0.3 * np.sqrt(2) * np.sin(2 * np.pi * 0.4 * t)
    entry = residuals.analysis(prob, _fake(prob, e), e[:, None])[0]
    assert entry["structure"]["dominant_frequency_hz"] == pytest.approx(0.4, abs=0.1)
    assert residuals.unexplained(prob, [entry])[0]["coordinate"] == "theta"


def _moving(rng, n: int = 4000, n_traj: int = 4, dt: float = 0.02) -> np.ndarray:
    """(n, 2) midpoints (q, its velocity) of a joint swinging through several radians at up to
    ~17 rad/s: a sum of three sines of random frequency and phase per recording."""
    t = np.arange(n // n_traj) * dt
    q = [sum(rng.uniform(0.5, 1.5) * np.sin(2 * np.pi * rng.uniform(0.1, 0.6) * t + rng.uniform(0, 6))
             for _ in range(3)) for _ in range(n_traj)]
    return np.concatenate([np.stack([x, np.gradient(x, dt)], axis=1) for x in q])


def test_a_residual_of_the_position_is_flagged_where_it_is_white_in_time():
    """Monte Carlo: with the noise of a perfect model (n_{k+1} - n_k) over a swinging joint, the
    test by position (neighbours in position at least 10 samples apart) gives Q with the
    chi^2(20) mean (20 +- 2 over 100 draws) and flags nothing at the P_MIN level. A cogging-like
    force sin(2 pi q / 0.2 rad) of 0.5 noise standard deviations, which the joint crosses at up
    to ~80 periods a second and so is white in time, is flagged by position and by nothing else
    (share 0.087; at a 0.05 rad period 0.020, at the SHARE_MIN floor)."""
    prob = diagnose.resolve_approx("pendulum")
    rng = np.random.default_rng(1)
    qs, flagged = [], 0
    for _ in range(100):
        e = np.diff(rng.standard_normal(4001))
        tr = _fake(prob, e)._replace(xm=_moving(rng))
        entry = residuals.analysis(prob, tr, e[:, None])[0]
        qs.append(entry["by_position"]["theta"]["q"])
        flagged += "structure" in entry
    assert abs(np.mean(qs) - 20.0) < 2.0 and flagged == 0, (np.mean(qs), flagged)
    xm = _moving(rng)
    e = np.diff(rng.standard_normal(4001)) + 0.5 * np.sqrt(2) * np.sin(2 * np.pi * xm[:, 0] / 0.2)
    entry = residuals.analysis(prob, _fake(prob, e)._replace(xm=xm), e[:, None])[0]
    assert entry["p_value"] > 1e-3 and entry["structure"]["with_position"] == "theta"
    assert not entry["structure"]["in_time"] and entry["by_position"]["theta"]["share"] > 0.05
    u = residuals.unexplained(prob, [entry])[0]
    assert u["test"] == "by_position" and "a function of theta" in u["why"]


def test_an_included_model_loads_from_any_directory(tmp_path, monkeypatch):
    (tmp_path / "parts").mkdir()
    (tmp_path / "parts" / "body.xml").write_text(
        '<mujoco><worldbody><body name="b"><joint name="j" type="hinge" axis="0 1 0"/>'
        '<geom size="0.1" mass="1"/></body></worldbody></mujoco>')
    (tmp_path / "m.xml").write_text('<mujoco><include file="parts/body.xml"/>'
                                    '<actuator><motor name="m" joint="j"/></actuator></mujoco>')
    monkeypatch.chdir(os.path.dirname(__file__))
    assert diagnose.resolve_approx(str(tmp_path / "m.xml")).model.state_names == ("j", "j_dot")


def test_explanations_the_recordings_cannot_separate_are_reported_together():
    """Under a pure velocity feedback u = -0.6 q_dot (measured), extra damping of 0.15 on the
    pendulum and a motor gain of 1.25 move the recordings the same way: the report names one and
    lists the other beside it as equivalent on the held-out data (within 2 %), with how to
    separate them; each recovers the truth (damping 0.15 +- 5 %, or 0.6 (g - 1) = 0.15 +- 5 %)."""
    from pirem import plant as plants

    pl = plants.load(os.path.join(os.path.dirname(__file__), "..", "models", "pendulum_wall.xml"))
    mj = plants.without_unmodeled(pl)
    mj.dof_damping[mj.jnt_dofadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, pl.approx.actuated)]] += 0.15
    v = pl.state_names.index(pl.approx.velocity_of(pl.approx.actuated))

    def recs(seed, n):
        rng, out = np.random.default_rng(seed), []
        for i in range(n):
            x0 = np.array([rng.uniform(1.5, 2.5) * rng.choice([-1, 1]), rng.normal()])
            t, _, xm, u = record.simulate(pl, x0, lambda x: -0.6 * x[v], 200, 0.02, mj=mj,
                                          noise_std=pl.task.noise_std, rng=rng)
            out.append(recordings.Recording(f"r{i}", t, xm, u))
        return out

    rep = diagnose.diagnose(diagnose.resolve_approx("pendulum"), recs(1, 4), recs(2, 2), log=lambda *a: None,
                            with_gp=False).report
    assert len(rep["effects"]) == 1, rep["effects"]
    e = rep["effects"][0]
    both = [(e["effect"], e["params"]), *((a["effect"], a["params"]) for a in e.get("alternatives", []))]
    kinds = {k for k, _ in both}
    assert kinds == {"viscous_damping", "actuator_gain"}, both
    for k, p in both:
        extra = p["coefficient"] if k == "viscous_damping" else 0.6 * (p["gain"] - 1.0)
        assert abs(extra - 0.15) < 0.0075, (k, p)
    assert "velocity" in e["alternatives"][0]["separate_by"] or "command" in e["alternatives"][0]["separate_by"]


def test_a_coarsely_sampled_swing_is_not_still_and_a_noisy_still_joint_is(tmp_path):
    """The still-joint test: a joint swinging at 1.2 Hz sampled at 10 Hz (successive differences
    as large as its spread, so the spread alone reads as noise) moves, because its recorded
    velocity integrates to its steps; a recorded joint that is only measurement noise
    (0.002 rad, velocity too) is still."""
    prob = diagnose.resolve_approx(_servo2(tmp_path))
    rng = np.random.default_rng(3)
    t = np.arange(80) * 0.1
    w = 2 * np.pi * 1.2
    x = np.stack([0.6 * np.sin(w * t), 0.6 * w * np.cos(w * t), np.zeros_like(t), np.zeros_like(t)], axis=1)
    x += 0.002 * rng.standard_normal(x.shape)
    rec = recordings.Recording("swing", t, x, np.zeros((80, 2)))
    q, dq = x[:, 0], np.diff(x[:, 0])
    assert q.std() <= 3.0 * np.median(np.abs(dq - np.median(dq))) * 1.4826 / np.sqrt(2)   # the spread alone reads as noise
    assert diagnose.problem.still_joints(prob, [rec]) == frozenset({"elbow"})
