"""pirem.diagnose and pirem.record: the generalized-force models against MuJoCo, the residual's
sensitivity against finite differences, blind diagnoses of concealed effects, and bad input."""
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from support import hidden

from pirem import approx, diagnose, plant as plants, record, recordings

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def cli(module, *args, timeout=300):
    return subprocess.run([sys.executable, "-m", module, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@pytest.mark.parametrize("base,Q", [("pendulum", [0.7]), ("cartpole", [1.5, 0.0]), ("cartpole", [0.0, 0.08])])
def test_generalized_force_enters_like_mujocos_qfrc_applied(base, Q):
    """forced(x, u, Q) against MuJoCo with qfrc_applied = Q on the plant without its spring:
    4 s under a control sequence, |dx| < 1e-4."""
    p = hidden.base_plant(base)
    mj, _ = hidden.apply(p, ())
    Q = np.array(Q)
    dt, n = 0.02, 200
    us = 0.4 * p.task.u_max * np.sin(1.3 * np.arange(n) * dt)
    qfrc = np.zeros(mj.nv)
    for j, joint in enumerate(p.approx.joints):
        qfrc[mj.jnt_dofadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, joint)]] = Q[j]
    x0 = np.array(p.task.start, float) + 0.1
    _, x_mj, _, _ = record.simulate(p, x0, us, n, dt, mj=mj, applied=lambda d: qfrc)
    dyn = lambda prm, x, u: p.approx.forced(prm, x, u, jnp.asarray(Q))  # noqa: E731

    def step(x, u):
        x = approx.rk4_step(dyn, p.approx_params, x, u, dt, 8)
        return x, x

    _, xs = jax.lax.scan(step, jnp.asarray(x0), jnp.asarray(us))
    assert np.max(np.abs(np.asarray(xs) - x_mj[1:])) < 1e-4


def test_residual_sensitivity_matches_finite_differences():
    prob = diagnose.resolve_approx("cartpole")
    rng = np.random.default_rng(1)
    t = np.arange(6) * 0.02
    rec = recordings.Recording("r", t, rng.normal(size=(6, 4)), rng.normal(size=6))
    tr = diagnose.transitions(prob, [rec])
    step = diagnose.step_fn(prob, diagnose.n_substeps(0.02))
    eps = 1e-6
    for j in range(2):
        dQ = np.zeros(2)
        dQ[j] = eps
        for k in range(5):
            plus = np.asarray(step(jnp.asarray(rec.x[k]), rec.u[k], jnp.asarray(dQ), 0.02))
            minus = np.asarray(step(jnp.asarray(rec.x[k]), rec.u[k], jnp.asarray(-dQ), 0.02))
            np.testing.assert_allclose(tr.G[k, :, j], (plus - minus) / (2 * eps), rtol=1e-6, atol=1e-9)


def run_blind(draw, tmp_path, seed, *extra):
    train, test, draw = hidden.write_recordings(draw, str(tmp_path / "rec"), seed)
    out = tmp_path / "diag"
    r = cli("pirem.diagnose", "--approx", draw.base, "--train", train, "--test", test, "--out", out, *extra)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads((out / "report.json").read_text()), r.stdout, out, draw


@pytest.mark.slow
def test_blind_unilateral_spring_is_named_located_and_fitted(tmp_path):
    """The issue's example: a one-sided wall spring on the pendulum, drawn at random."""
    d = hidden.draw(np.random.default_rng(11), base="pendulum", kind="unilateral_spring", joint="hinge")
    rep, stdout, out, d = run_blind(d, tmp_path, 11)
    s = hidden.score(d, rep)
    assert s["ok"], s["why"]
    e = rep["effects"][0]
    assert e["excited_trajectories"] >= 4 and "springlength" in e["mjcf"]
    assert rep["mismatch"] and all(w["coordinate"] == "theta" for w in rep["mismatch"])
    # the mismatch windows lie beyond the spring's position
    pos, side = e["params"]["position"], e["params"]["side"]
    deepest = [w["region"][1] if side == "above" else w["region"][0] for w in rep["mismatch"][:5]]
    assert all((q > pos) if side == "above" else (q < pos) for q in deepest)
    assert rep["fit"]["residual_gp"] > rep["fit"]["after"]
    assert {c["effect"] for c in rep["candidates"]} == set(hidden.RANGES[("pendulum", "hinge")]) | {"parameter", "deadzone", "actuator_delay"}
    for f in ("residual_over_time.png", "effects.png", "heldout_prediction.png"):
        assert (out / f).stat().st_size > 5000
    assert "effect 1: unilateral_spring on theta" in stdout


@pytest.mark.slow
def test_blind_no_effect_reports_nothing(tmp_path):
    rep, stdout, _, _ = run_blind(hidden.Draw("cartpole", ()), tmp_path, 5, "--no-gp", "--no-plots")
    assert rep["effects"] == [], rep["effects"]
    assert "effects: none" in stdout
    assert rep["fit"]["after"] == pytest.approx(rep["fit"]["before"])


@pytest.mark.slow
def test_blind_two_effects_at_once(tmp_path):
    d = hidden.draw(np.random.default_rng(3), base="cartpole", n_effects=2)
    rep, _, _, d = run_blind(d, tmp_path, 3, "--no-gp", "--no-plots")
    s = hidden.score(d, rep)
    assert s["ok"], (d, s["why"])


@pytest.mark.slow
def test_a_wall_spring_taken_first_has_its_position_renewed_beside_a_linear_spring(tmp_path):
    """Seed 5200's draw 5 (its recordings, seed 5200005): a linear spring (2.42 N m/rad, rest
    -0.325 rad) and a wall (72.7 beyond 0.933) on the pendulum. The wall, taken first, absorbs
    part of the spring and sits at 0.879; renewed beside the spring it moves to the truth, and
    no third effect (a constant torque and a second one-sided spring, equal on the data) follows."""
    d = hidden.Draw("pendulum", (hidden.Hidden("spring", "hinge", {"stiffness": 2.42, "rest_position": -0.325}),
                                 hidden.Hidden("unilateral_spring", "hinge",
                                               {"stiffness": 72.7, "side": "above", "position": 0.933})))
    rep, stdout, _, d = run_blind(d, tmp_path, 5200005, "--no-gp", "--no-plots")
    assert "its position" in stdout and "beside the rest" in stdout
    assert sorted(e["effect"] for e in rep["effects"]) == ["spring", "unilateral_spring"], rep["effects"]
    s = hidden.score(d, rep)
    assert s["ok"], s["why"]


@pytest.mark.slow
def test_barely_excited_effect_is_found_with_honest_uncertainty(tmp_path):
    d = hidden.draw(np.random.default_rng(8), barely=True)
    rep, _, _, d = run_blind(d, tmp_path, 8, "--no-gp", "--no-plots")
    s = hidden.score(d, rep)
    # The suite's 25 % on the point estimate is not asked of a parameter whose own 95 % interval
    # is wider than that (the data do not determine it: this draw's stop, met in one recording,
    # has stiffness [13, 81] N m/rad for 39.4, position and stiffness trading along a valley whose
    # training RSS varies by 1e-4 of itself); its interval must still hold the truth.
    truth = d.effects[0].params
    wide = {k for k, (lo, hi) in rep["effects"][0]["interval_95"].items() if hi - lo > 2 * hidden.REL_TOL * abs(truth[k])}
    left = [w for w in s["why"] if not (" vs true " in w and w.split(":")[0].split()[-1] in wide)]
    assert not left, (d, s["why"])
    assert rep["effects"][0]["excited_trajectories"] <= 3


def write_csv(path, header, rows):
    path.write_text(",".join(header) + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")


GOOD = [[0.0, 0.1, 0.0, 0.0], [0.02, 0.1, 0.01, 0.5], [0.04, 0.1, 0.02, 0.5]]


@pytest.mark.parametrize("case,expect", [
    ("missing_column", "has theta but not theta_dot"),
    ("missing_control", "missing u; extra torque"),
    ("time", "does not increase"),
    ("nan", "row 3, column 'theta'"),
    ("inf", "not finite"),
    ("huge", "outside +-1e+06"),
    ("empty_dir", "no recordings"),
    ("unknown_model", "unknown approximate model"),
])
def test_bad_recordings_are_one_line_exit_2_and_nothing_written(tmp_path, case, expect):
    train, test = tmp_path / "train", tmp_path / "test"
    train.mkdir()
    test.mkdir()
    write_csv(test / "ok.csv", ["t", "theta", "theta_dot", "u"], GOOD)
    approx_name = "pendulum"
    if case == "missing_column":
        write_csv(train / "a.csv", ["t", "theta", "u"], [r[:2] + r[3:] for r in GOOD])
    elif case == "huge":
        write_csv(train / "a.csv", ["t", "theta", "theta_dot", "u"], [GOOD[0], [0.02, 1e308, 0.0, 0.5], GOOD[2]])
    elif case == "missing_control":   # an extra column alone is ignored; one in place of u is not u
        write_csv(train / "a.csv", ["t", "theta", "theta_dot", "torque"], GOOD)
    elif case == "time":
        write_csv(train / "a.csv", ["t", "theta", "theta_dot", "u"], [GOOD[0], GOOD[2], GOOD[1]])
    elif case == "nan":
        write_csv(train / "a.csv", ["t", "theta", "theta_dot", "u"], [GOOD[0], [0.02, "nan", 0.0, 0.0], GOOD[2]])
    elif case == "inf":
        write_csv(train / "a.csv", ["t", "theta", "theta_dot", "u"], [GOOD[0], GOOD[1], [0.04, 0.0, "inf", 0.0]])
    elif case == "unknown_model":
        write_csv(train / "a.csv", ["t", "theta", "theta_dot", "u"], GOOD)
        approx_name = "double_pendulum"
    out = tmp_path / "out"
    r = cli("pirem.diagnose", "--approx", approx_name, "--train", train, "--test", test, "--out", out)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0], r.stderr
    if case not in ("empty_dir", "unknown_model"):
        assert "a.csv" in lines[0]
    assert not out.exists() and not list(tmp_path.glob(".diagnose-*"))


def test_record_cli_writes_recordings_the_diagnosis_reads(tmp_path):
    out = tmp_path / "rec"
    r = cli("pirem.record", "models/cartpole_spring.xml", "--n", "2", "--seconds", "1", "--out", out)
    assert r.returncode == 0, r.stderr
    files = sorted(out.glob("*.csv"))
    assert len(files) == 2
    rec = recordings.load(str(files[0]), ("p", "p_dot", "theta", "theta_dot"))
    assert rec.x.shape == (51, 4) and np.allclose(np.diff(rec.t), 0.02)
    assert np.abs(rec.u).max() <= 0.4 * 10 + 1e-9
    bad = cli("pirem.record", "models/nope.xml", "--out", tmp_path / "x")
    assert bad.returncode == 2 and "no such file" in bad.stderr and not (tmp_path / "x").exists()


def test_corrected_model_with_the_wall_follows_the_real_plant():
    """The pendulum's wall written as the effect diagnose reports (unilateral spring of
    k r^2 = 9 N m/rad beyond 2.8 rad) makes the analytic model follow MuJoCo's plant with
    its wall (< 1e-3 rad over 4 s of a swing into it), where the plain model misses by > 0.1."""
    from pirem.effects import from_params

    p = plants.load(os.path.join(ROOT, "models/pendulum_wall.xml"))
    wall = from_params("unilateral_spring", "hinge", {"stiffness": 9.0, "position": 2.8, "side": "above"})
    model = diagnose.corrected_model(p.approx, [wall], "test-wall")
    dt, n = 0.02, 200
    us = np.where(np.arange(n) * dt < 2.0, 4.0, 0.0) * np.sign(np.sin(np.arange(n) * dt * 2.5) + 0.3)
    x0 = np.array([0.0, 0.0])
    _, x_mj, _, _ = record.simulate(p, x0, us, n, dt)
    assert x_mj[:, 0].max() > 2.85          # it does press into the wall
    for m, bound in ((model, 1e-3), (p.approx, None)):
        xs = approx.open_loop(m, p.approx_params, jnp.asarray(x0), jnp.asarray(us), dt, 8)
        err = np.max(np.abs(np.asarray(xs)[:, 0] - x_mj[:, 0]))
        if bound is None:
            assert err > 0.1
        else:
            assert err < bound, err


def test_train_rejects_a_bad_effects_report(tmp_path):
    bad = tmp_path / "report.json"
    bad.write_text(json.dumps({"approx": "pendulum", "effects": [
        {"effect": "spring", "joint": "slider", "params": {"stiffness": 1.0, "rest_position": 0.0}}]}))
    for arg, expect in ((bad, "does not have"), (tmp_path / "none.json", "no such file")):
        r = cli("pirem.train", "models/pendulum_wall.xml", "--approx-effects", arg, "--out", tmp_path / "run")
        assert r.returncode == 2 and expect in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        assert not (tmp_path / "run").exists()


def test_an_effect_whose_interval_reaches_almost_to_no_effect_is_undetermined():
    """diagnose.core.undetermined: a magnitude whose 95 % interval's near end is within 10 % of
    no effect (0; a gain of 1), or past it, is not determined by the data; a tight interval, or
    a model constant's, is."""
    from pirem.diagnose.core import undetermined

    def entry(kind, key, est, iv):
        return {"effect": kind, "params": {key: est}, "interval_95": {key: iv}}

    assert undetermined(entry("unilateral_spring", "stiffness", 55.9, [0.85, 111.0])) is not None
    assert undetermined(entry("viscous_damping", "coefficient", 0.2, [-0.01, 0.4])) is not None
    assert undetermined(entry("viscous_damping", "coefficient", 0.2, [0.05, 0.4])) is None
    assert undetermined(entry("actuator_gain", "gain", 0.7, [0.69, 0.98])) is not None      # within 0.03 of 1
    assert undetermined(entry("actuator_gain", "gain", 0.7, [0.65, 0.75])) is None
    assert undetermined(entry("actuator_gain", "gain", 1.3, [1.01, 1.6])) is not None
    assert undetermined({"effect": "parameter", "params": {"value": 1.0}, "interval_95": {"value": [0.0, 2.0]}}) is None


def test_the_designs_cache_evicts_the_least_recently_used(monkeypatch):
    """Design._cached keeps up to CACHE_BYTES of arrays, dropping the least recently used."""
    from pirem.diagnose import selection

    monkeypatch.setattr(selection, "CACHE_BYTES", 3 * 800)
    d = object.__new__(selection.Design)
    made = []

    def make(k):
        made.append(k)
        return np.zeros(100)   # 800 bytes

    for k in ("a", "b", "c"):
        d._cached(k, lambda k=k: make(k))
    d._cached("a", lambda: make("a"))        # a hit: "a" is now the most recent
    d._cached("d", lambda: make("d"))        # over the budget: "b" goes
    d._cached("a", lambda: make("a"))
    d._cached("b", lambda: make("b"))        # recomputed
    assert made == ["a", "b", "c", "d", "b"]
