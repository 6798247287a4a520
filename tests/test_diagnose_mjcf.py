"""pirem.diagnose on an MJCF approximate model: MuJoCo's batched one-step predictions against
mj_step, their force sensitivity against autodiff-free differences of a longer step, a blind
recovery of a derived plant's concealed friction, and the model files it refuses."""
import os

import mujoco
import numpy as np
import pytest

from pirem import derived, diagnose, plant as plants, record, recordings
from pirem.diagnose.problem import predict, predict_and_sensitivity
from pirem.effects import Effect
from pirem.errors import UserError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ARM = os.path.join(ROOT, "models", "arm_friction.xml")
CARTPOLE = os.path.join(ROOT, "models", "cartpole_spring.xml")


def _mj_step_reference(mj, model, x0, u, dt, force):
    """The same transitions by mj_step, the effect force set from the state before every step."""
    d = mujoco.MjData(mj)
    names = model.state_names
    out = []
    for x, uk in zip(x0, u):
        mujoco.mj_resetData(mj, d)
        for j in model.joints:
            jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, j)
            d.qpos[mj.jnt_qposadr[jid]] = x[names.index(model.position_of(j))]
            d.qvel[mj.jnt_dofadr[jid]] = x[names.index(model.velocity_of(j))]
        d.ctrl[0] = uk
        for _ in range(int(round(dt / mj.opt.timestep))):
            d.qfrc_applied[:] = 0.0
            d.qfrc_applied[0] = force(d.qpos[0])
            mujoco.mj_step(mj, d)
        xn = np.empty(len(names))
        for j in model.joints:
            jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, j)
            xn[names.index(model.position_of(j))] = d.qpos[mj.jnt_qposadr[jid]]
            xn[names.index(model.velocity_of(j))] = d.qvel[mj.jnt_dofadr[jid]]
        out.append(xn)
    return np.array(out)


def test_mujoco_one_step_predictions_match_mj_step():
    """The cart-pole's MJCF (two joints): the batched rollout under an extra constant generalized
    force equals an mj_step loop that applies the same force (to 1e-10)."""
    p = plants.load(CARTPOLE)
    mj = plants.without_unmodeled(p)
    prob = diagnose.Problem(derived.state_model(mj, p.path), {}, p.path, mj)
    rng = np.random.default_rng(0)
    x0 = rng.normal(scale=0.3, size=(12, 4))
    u = rng.uniform(-5, 5, 12)
    dt = np.full(12, p.task.ctrl_dt)
    Q = np.zeros((12, 2))
    Q[:, 0] = 0.7
    ref = _mj_step_reference(mj, prob.model, x0, u, p.task.ctrl_dt, lambda q: 0.7)
    assert np.max(np.abs(prob.steps.step(x0, u, dt, Q=Q) - ref)) < 1e-10
    assert np.max(np.abs(predict(prob, x0, u, dt) - _mj_step_reference(mj, prob.model, x0, u, p.task.ctrl_dt,
                                                                         lambda q: 0.0))) < 1e-10


def test_a_sample_stepped_in_one_call_equals_one_call_per_physics_step():
    """MujocoSteps.advance: a sample whose input and applied force are held (no effect whose force
    is evaluated per physics step) runs its physics steps in one mujoco.rollout call; with an
    effect of zero force among the candidates it takes one call per physics step. The two agree
    (to 1e-12), with a constant extra force Q and without."""
    from pirem.effects import from_params

    p = plants.load(CARTPOLE)
    mj = plants.without_unmodeled(p)
    prob = diagnose.Problem(derived.state_model(mj, p.path), {}, p.path, mj)
    rng = np.random.default_rng(2)
    x0, u, dt = rng.normal(scale=0.3, size=(9, 4)), rng.uniform(-5, 5, 9), np.full(9, p.task.ctrl_dt)
    zero = from_params("unilateral_spring", prob.model.joints[0], {"stiffness": 0.0, "position": 5.0, "side": "above"})
    Q = np.zeros((9, 2))
    Q[:, 1] = 0.3
    for q in (None, Q):
        one_call = prob.steps.step(x0, u, dt, Q=q)
        per_step = prob.steps.step(x0, u, dt, [zero], Q=q)
        assert np.max(np.abs(one_call - per_step)) < 1e-12


def test_mujoco_force_sensitivity_matches_a_larger_difference():
    """d x_{k+1} / d Q by central differences (h = 1e-4) against a one-sided difference with
    h = 1e-2 of the same steps: the step is near linear in a small constant force (2 %)."""
    p = plants.load(CARTPOLE)
    mj = plants.without_unmodeled(p)
    prob = diagnose.Problem(derived.state_model(mj, p.path), {}, p.path, mj)
    rng = np.random.default_rng(1)
    x0, u, dt = rng.normal(scale=0.3, size=(5, 4)), rng.uniform(-5, 5, 5), np.full(5, p.task.ctrl_dt)
    pred, G, Gu = predict_and_sensitivity(prob, x0, u, dt)
    for j in range(2):
        Q = np.zeros((5, 2))
        Q[:, j] = 1e-2
        fd = (prob.steps.step(x0, u, dt, Q=Q) - pred) / 1e-2
        assert np.allclose(G[:, :, j], fd, rtol=0.02, atol=1e-6)
    # the actuator's input: the motor's gear times its generalized force's column
    fd = (prob.steps.step(x0, u + 1e-2, dt) - pred) / 1e-2
    assert np.allclose(Gu[:, :, 0], fd, rtol=0.02, atol=1e-6)
    gear = float(mj.actuator_gear[0, 0])
    j = prob.joints.index(prob.actuator_joint(prob.actuators[0]))
    assert np.allclose(Gu[:, :, 0], gear * G[:, :, j], rtol=1e-3, atol=1e-8)


def test_the_diagnosis_recovers_a_derived_plants_concealed_friction(tmp_path):
    """arm_friction's derived model leaves out the shoulder's 0.5 N m frictionloss; diagnosed
    against that MJCF model (simulated by MuJoCo), blind, from 3 x 8 s recordings of the plant."""
    p = plants.load(ARM)
    record.record(p, str(tmp_path / "train"), n=3, seconds=8.0, seed=1)
    record.record(p, str(tmp_path / "test"), n=1, seconds=8.0, seed=2)
    prob = diagnose.resolve_approx(ARM)
    assert prob.mj is not None and prob.model.state_names == p.state_names
    train = recordings.load_dir(str(tmp_path / "train"), prob.model.state_names, "--train")
    test = recordings.load_dir(str(tmp_path / "test"), prob.model.state_names, "--test")
    rep = diagnose.diagnose(prob, train, test, seed=0, log=lambda *a: None, with_gp=False).report
    assert [(e["effect"], e["joint"]) for e in rep["effects"]] == [("coulomb_friction", "shoulder")]
    force = rep["effects"][0]["params"]["force"]
    lo, hi = rep["effects"][0]["interval_95"]["force"]
    assert abs(force - 0.5) < 0.025 and lo <= 0.5 <= hi, (force, lo, hi)
    assert rep["fit"]["after"] < 0.5 * rep["fit"]["before"]


def test_a_plain_mujoco_model_is_an_approximate_model_and_free_joints_are_refused(tmp_path):
    plain = tmp_path / "arm.xml"
    plain.write_text("""<mujoco><option timestep="0.002"/><worldbody><body>
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.1"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.5" size="0.03" mass="1"/>
      <body pos="0 0 -0.5"><joint name="elbow" type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.4" size="0.03" mass="0.5"/></body></body></worldbody>
      <actuator><motor joint="shoulder" gear="2"/></actuator></mujoco>""")
    prob = diagnose.resolve_approx(str(plain))
    assert prob.model.state_names == ("shoulder", "shoulder_dot", "elbow", "elbow_dot")
    assert prob.actuator_input(np.array([1.5]), "") == 1.5 and prob.damping("shoulder") == pytest.approx(0.1)
    assert prob.actuator("").law == "motor" and prob.control_unit("") == "N m / 2 (its gear)"
    assert prob.controls == ("u",) and prob.actuator_joint("") == "shoulder"
    free = tmp_path / "free.xml"
    free.write_text('<mujoco><worldbody><body><freejoint name="root"/><geom size="0.1"/></body></worldbody></mujoco>')
    with pytest.raises(UserError, match="free or ball joint"):
        diagnose.resolve_approx(str(free))


def test_effects_put_into_the_mjmodel_act_as_the_fitted_forces():
    """corrected_mjmodel (what discovery does to a derived model): a spring (on top of the
    model's own, on the cart-pole's slider), damping and a gain on a motor with gear 2 give the
    same steps as the effects' forces applied by qfrc_applied at each physics step's
    extrapolated midpoint (to 5e-4 over a 0.1 s period, velocities of order 1; the gain exactly).
    Taken at the step's start instead, the spring's error is 50 times larger (first order)."""
    from pirem.effects import corrected_mjmodel

    p = plants.load(CARTPOLE)
    mj = plants.without_unmodeled(p)
    jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, derived.state_model(mj, p.path).joints[0])
    mj.jnt_stiffness[jid], mj.qpos_spring[mj.jnt_qposadr[jid]] = 4.0, 0.2   # a spring of its own
    mj.actuator_gear[0, 0] = 2.0
    prob = diagnose.Problem(derived.state_model(mj, p.path), {}, p.path, mj)
    slider, hinge = prob.model.joints
    effs = [Effect("spring", slider, (30.0, 0.6)), Effect("viscous_damping", hinge, (0.05,)),
            Effect("actuator_gain", prob.model.actuated, (-0.2,))]
    rng = np.random.default_rng(2)
    x0, u, dt = rng.normal(scale=0.3, size=(8, 4)), rng.uniform(-3, 3, 8), np.full(8, p.task.ctrl_dt)
    forced = prob.steps.step(x0, u, dt, effs)
    fixed = diagnose.Problem(prob.model, {}, p.path, corrected_mjmodel(mj, effs))
    assert np.max(np.abs(fixed.steps.step(x0, u, dt) - forced)) < 5e-4
    assert mj.jnt_stiffness[jid] == 4.0, "the model itself is not changed"


ARM2 = os.path.join(ROOT, "models", "robots", "arm2.xml")


@pytest.mark.slow
def test_two_joints_two_motors_a_plain_model_two_concealed_effects(tmp_path):
    """models/robots/arm2.xml (no pirem fields) as the approximate model; the "real" arm has 0.15
    N m of dry friction on the elbow and a shoulder motor at 0.8 of its gear. Recorded by
    pirem.record's plain-model route (u_ACTUATOR columns), diagnosed blind: both named, on the
    right joint and actuator, within 3 % and inside their intervals."""
    real = mujoco.MjModel.from_xml_path(ARM2)
    real.dof_frictionloss[1] = 0.15
    real.actuator_gear[0, 0] = 0.8
    record.record_model(ARM2, str(tmp_path / "train"), n=3, seconds=8, noise=0.002, seed=1, mj=real)
    record.record_model(ARM2, str(tmp_path / "test"), n=1, seconds=8, noise=0.002, seed=2, mj=real)
    prob = diagnose.resolve_approx(ARM2)
    assert prob.controls == ("u_shoulder_motor", "u_elbow_motor")
    train = recordings.load_dir(str(tmp_path / "train"), prob.model.state_names, "--train", prob.controls)
    test = recordings.load_dir(str(tmp_path / "test"), prob.model.state_names, "--test", prob.controls)
    assert train[0].u.shape == (401, 2)
    rep = diagnose.diagnose(prob, train, test, seed=0, log=lambda *a: None, with_gp=False).report
    found = {(e["effect"], e["joint"], e.get("actuator")): e for e in rep["effects"]}
    assert set(found) == {("coulomb_friction", "elbow", None), ("actuator_gain", "shoulder", "shoulder_motor")}
    for key, name, truth in ((("coulomb_friction", "elbow", None), "force", 0.15),
                             (("actuator_gain", "shoulder", "shoulder_motor"), "gain", 0.8)):
        e = found[key]
        lo, hi = e["interval_95"][name]
        assert abs(e["params"][name] - truth) < 0.03 * truth and lo <= truth <= hi, (key, e["params"], lo, hi)
    assert 'name="shoulder_motor"' in found[("actuator_gain", "shoulder", "shoulder_motor")]["mjcf"]


def test_mismatched_columns_and_free_joints_are_one_line_exit_2_nothing_written(tmp_path):
    import subprocess
    import sys

    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / "a.csv").write_text("t,shoulder,shoulder_dot,elbow,elbow_dot,u,u_wrist\n"
                               + "\n".join(f"{0.02 * k},0,0,0,0,0,0" for k in range(5)) + "\n")
    free = tmp_path / "free.xml"
    free.write_text('<mujoco><worldbody><body><freejoint name="root"/><geom size="0.1"/></body></worldbody></mujoco>')
    for approx, expect in ((ARM2, "missing u_shoulder_motor, u_elbow_motor; extra u, u_wrist"),
                           (str(free), "free or ball joint")):
        out = tmp_path / "out"
        r = subprocess.run([sys.executable, "-m", "pirem.diagnose", "--approx", approx, "--train", str(rec),
                            "--test", str(rec), "--out", str(out)], capture_output=True, text=True, timeout=120)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and expect in lines[0], r.stderr
        assert not out.exists()


@pytest.mark.slow
def test_a_wrong_mass_is_found_as_a_parameter(tmp_path):
    """arm2's real forearm weighs 0.9 kg where the model says 0.6 (its inertia scaled with it):
    named as the constant fore.mass, within 1 % and inside its interval, from 2 x 8 s."""
    from pirem.effects import set_param

    real = mujoco.MjModel.from_xml_path(ARM2)
    set_param(real, "fore.mass", 0.9)
    record.record_model(ARM2, str(tmp_path / "train"), n=2, seconds=8, noise=0.002, seed=3, mj=real)
    record.record_model(ARM2, str(tmp_path / "test"), n=1, seconds=8, noise=0.002, seed=4, mj=real)
    prob = diagnose.resolve_approx(ARM2)
    load = lambda d: recordings.load_dir(str(tmp_path / d), prob.model.state_names, d, prob.controls)  # noqa: E731
    dg = diagnose.diagnose(prob, load("train"), load("test"), seed=0, log=lambda *a: None, with_gp=False)
    rep = dg.report
    assert [(e["effect"], e["params"]["name"]) for e in rep["effects"]] == [("parameter", "fore.mass")]
    from pirem.diagnose.plots import plots  # every plot, a constant's effect one included
    assert len(plots(dg, prob, load("train"), load("test"), str(tmp_path))) == 4
    e = rep["effects"][0]
    lo, hi = e["interval_95"]["value"]
    assert abs(e["params"]["value"] - 0.9) < 0.009 and lo <= 0.9 <= hi and e["params"]["nominal"] == 0.6
    assert e["units"]["value"] == "kg" and e["joint"] == "elbow" and e["mjcf"].startswith('<body name="fore">')


def _diagnose_draw(case, work, seed: int) -> dict:
    """Record one of benchmarks/hidden_more's draws and diagnose it (no GP): its report."""
    train, test = case.write(str(work), seed)
    prob = diagnose.resolve_approx(case.approx)
    load = lambda d: recordings.load_dir(d, prob.model.state_names, "rec", prob.controls)  # noqa: E731
    return diagnose.diagnose(prob, load(train), load(test), seed=0, log=lambda *a: None, with_gp=False).report


def _hidden_more():
    import sys
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import hidden_more
    return hidden_more


@pytest.mark.parametrize("samples", [(0.25, 0.75), (1.2, 2.8)], ids=["below-one-sample", "two-samples"])
def test_a_control_delay_is_found(tmp_path, samples):
    """The pendulum's motor gets each new command a whole number of 0.5 ms physics steps late
    (benchmarks/hidden_more's delay draw, seed 1: 10 ms of the 20 ms sample, or 40.5 ms, two
    samples and a fraction): named actuator_delay, within 5 % and inside its interval, from
    8 x 10 s of random excitation; the held-out prediction improves."""
    case = _hidden_more()._delay_case(np.random.default_rng(1), samples)
    assert case.approx == "pendulum"
    truth = case.truth[0][2]["delay_s"]
    assert samples[0] * 0.02 <= truth <= samples[1] * 0.02
    rep = _diagnose_draw(case, tmp_path, 1)
    assert [e["effect"] for e in rep["effects"]] == ["actuator_delay"], rep["effects"]
    e = rep["effects"][0]
    lo, hi = e["interval_95"]["delay_s"]
    assert abs(e["params"]["delay_s"] - truth) < 0.05 * truth and lo <= truth <= hi, (e["params"], lo, hi, truth)
    assert rep["fit"]["after"] < rep["fit"]["before"]


@pytest.mark.slow
def test_a_dead_band_is_found(tmp_path):
    """benchmarks/hidden_more's deadzone draw, seed 0 (a dead band on an analytic plant's motor):
    named deadzone, width within 5 % and inside its interval, fraction near 1."""
    case = _hidden_more()._deadzone_case(np.random.default_rng(0))
    truth = case.truth[0][2]["width"]
    rep = _diagnose_draw(case, tmp_path, 0)
    assert [e["effect"] for e in rep["effects"]] == ["deadzone"], rep["effects"]
    e = rep["effects"][0]
    lo, hi = e["interval_95"]["width"]
    assert abs(e["params"]["width"] - truth) < 0.05 * truth and lo <= truth <= hi and 0.9 < e["params"]["fraction"] < 1.1


def test_von_neumann_ratio_tells_noise_from_a_smooth_mismatch():
    """Against its theoretical values (tolerance 0.05 on 20 000 samples, standard error ~0.01):
    white noise 2, differenced white noise (the one-step residual's n_{k+1} - n_k) 3; a slow
    sine plus noise of a tenth its size far below the 1.5 threshold."""
    from pirem.diagnose.uncertainty import von_neumann_ratio
    rng = np.random.default_rng(0)
    n = rng.normal(size=(20001, 1))
    traj = np.repeat([0, 1], 10000)
    t = np.arange(20000) * 0.02
    smooth = np.sin(2 * np.pi * 0.3 * t)[:, None] + 0.1 * n[:-1]
    ratios = [von_neumann_ratio(r, traj)[0] for r in (n[:-1], np.diff(n, axis=0), smooth)]
    assert abs(ratios[0] - 2.0) < 0.05 and abs(ratios[1] - 3.0) < 0.05 and ratios[2] < 0.1, ratios


def test_an_out_of_vocabulary_mismatch_is_flagged_not_named(tmp_path):
    """benchmarks/hidden_more's oov draw, seed 1: a cogging force A sin(2 pi theta / P) on the
    pendulum, spread over every recording, so no window stands out against the noise level it
    sets. Nothing is named, and the smooth residual is reported under ``unexplained``."""
    case = _hidden_more()._oov_case(np.random.default_rng(1))
    assert case.approx == "pendulum"
    rep = _diagnose_draw(case, tmp_path, 1)
    assert rep["effects"] == []
    assert [u["coordinate"] for u in rep["unexplained"] if "von_neumann_ratio" in u or u.get("test") == "ljung_box"] \
        == ["theta"], rep["unexplained"]
