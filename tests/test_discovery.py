"""Discovery inside Algorithm 1 (pirem.discovery, pirem.replan.discover_after): the acceptance rule,
no false discovery on an exact model, the block bootstrap's coverage from one recording, the
re-expression of earlier rollouts' data against a new nominal, and a short CLI run whose second
rollout is pi^a re-planned on the corrected model."""
import json
import os
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest

from pirem import discovery, plant as plants, recordings
from pirem.diagnose import Problem, transitions
from pirem.diagnose.problem import robust_sigma
from pirem.diagnose.selection import Spec
from pirem.diagnose.uncertainty import bootstrap

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PENDULUM = os.path.join(ROOT, "models", "pendulum_wall.xml")


def _entry(kind, joint, drop, interval, excited=1, key="stiffness", value=10.0):
    return {"effect": kind, "joint": joint, "coordinate": joint, "params": {key: value},
            "interval_95": {key: interval}, "excited_trajectories": excited, "units": {},
            "evidence": {"bic_gain": drop, "bic_gain_drop_one": drop}}


def test_the_acceptance_rule_keeps_only_what_the_data_carries():
    real = _entry("spring", "slider", 400.0, [24.0, 26.0])
    spurious = _entry("unilateral_spring", "slider", 51.0, [0.56, 1013.0], excited=0)
    same_joint = _entry("viscous_damping", "slider", 30.0, [0.1, 0.3], key="coefficient", value=0.2)
    negative = _entry("coulomb_friction", "hinge", -8.2, [0.1, 0.4], key="force", value=0.2)
    zero_in = _entry("constant_force", "hinge", 40.0, [-0.1, 0.3], key="force", value=0.1)
    gain_one = _entry("actuator_gain", "hinge", 40.0, [0.9, 1.2], key="gain", value=1.05)
    acc, rej = discovery.accept([real, spurious, same_joint, negative, zero_in, gain_one], n_fitted=1)
    assert acc == [real]
    why = {(r["effect"]): r["why"] for r in rej}
    assert "excited" in why["unilateral_spring"] and "stronger" in why["viscous_damping"]
    assert "drop-one" in why["coulomb_friction"] and "includes 0" in why["constant_force"]
    assert "includes 1" in why["actuator_gain"]
    # from two or more rollouts, two effects on one joint may both stay
    acc, _ = discovery.accept([real, same_joint], n_fitted=2)
    assert acc == [real, same_joint]


def test_a_spring_the_data_do_not_place_is_left_to_the_gp():
    """The two-motor arm's elastic cable, seen over one reach, fitted as joint springs whose rest
    positions' 95 % intervals span tens of radians (arm2_cable, seed 0: [-33.9, 0.71] over 1.9 rad
    covered): not accepted; a tether placed within the range the rollouts covered is."""
    def spring(joint, rest):
        e = _entry("spring", joint, 300.0, [0.8, 3.6], value=2.5)
        e["params"]["rest_position"], e["interval_95"]["rest_position"] = 0.1, rest
        return e
    cable, tether = spring("shoulder", [-33.88, 0.71]), spring("slider", [-0.025, 0.015])
    spans = {"shoulder": 1.9, "slider": 1.4}
    acc, rej = discovery.accept([cable, tether], n_fitted=1, spans=spans)
    assert acc == [tether] and "do not place it" in rej[0]["why"] and rej[0]["joint"] == "shoulder"
    # a rest position determined to twice the covered range still counts as placed
    acc, _ = discovery.accept([spring("shoulder", [-2.0, 1.8])], n_fitted=1, spans=spans)
    assert len(acc) == 1


def _closed_loop(p, mj, seed):
    """A noisy real rollout of an energy-pumping controller, u = u_max sign(theta_dot): the
    pendulum swings up and (with the wall) presses into it."""
    return plants.rollout(p, lambda x: p.task.u_max * np.sign(x[1] + 1e-3), np.random.default_rng(seed), model=mj)


def test_no_false_discovery_on_an_exact_model_and_the_wall_found_with_it():
    p = plants.load(PENDULUM)
    prob = Problem(p.approx, p.approx_params, p.path)
    exact = discovery.discover(prob, [_closed_loop(p, plants.without_unmodeled(p), 1)], seed=0)
    assert exact.error is None and exact.accepted == [], exact.accepted
    real = _closed_loop(p, p.model, 1)
    assert np.max(real.x_true[:, 0]) > 2.85, "the rollout must press into the wall"
    found = discovery.discover(prob, [real], seed=0)
    assert [e["effect"] for e in found.accepted] == ["unilateral_spring"], found
    assert found.error_after < found.error_before


def test_a_diagnosis_that_cannot_run_changes_nothing():
    p = plants.load(PENDULUM)
    short = plants.Trajectory(np.arange(3) * 0.1, np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((2, 1)), np.zeros((1, 1)), "ok")
    found = discovery.discover(Problem(p.approx, p.approx_params, p.path), [short], seed=0)
    assert found.accepted == [] and found.error and "\n" not in found.error


@pytest.mark.slow
def test_block_bootstrap_from_one_recording_covers_the_true_stiffness():
    """One 8 s recording of the analytic pendulum with a hidden spring of 2 N m/rad, measured with
    the plants' noise (0.01), 20 noise draws: the 95 % interval of the block bootstrap covers 2 in
    at least 16 (P(fewer | 95 % coverage) = 1.6 %), and no interval is degenerate."""
    p = plants.load(PENDULUM)
    prob = Problem(p.approx, p.approx_params, p.path)
    k_true = 2.0
    from pirem import approx

    model = approx.with_forces(p.approx, "test-k2", lambda x, u: jnp.array([-k_true * x[0]]))
    dt, n = 0.05, 160
    us = 1.5 * np.sign(np.sin(np.arange(n) * dt * 1.3))
    xs = np.asarray(approx.open_loop(model, p.approx_params, jnp.array([0.3, 0.0]), jnp.asarray(us), dt, 10))
    covered, widths = 0, []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        rec = recordings.Recording("r", np.arange(n + 1) * dt, xs + 0.01 * rng.standard_normal(xs.shape),
                                   np.append(us, 0.0))
        tr = transitions(prob, [rec])
        sigma = robust_sigma(tr.r[:, prob.vel_idx])
        (iv,) = bootstrap(prob, tr, sigma, [Spec("spring", "hinge")], 1, rng, n_boot=60)
        lo, hi = iv["stiffness"]
        covered += lo <= k_true <= hi
        widths.append(hi - lo)
    assert covered >= 16, (covered, widths)
    assert min(widths) > 0


FAST = ["--set", "pia_iters=60", "--set", "pia_restarts=4", "--set", "pia_starts=2", "--set", "replan_starts=2", "--set", "replan_polish_starts=4", "--set", "replan_polish_iters=50", "--set", "replan_restarts=4,4,4",
        "--set", "replan_iters=60,60,60",
        "--set", "policy_iters=20", "--set", "gp_steps=10", "--set", "eval_rollouts=2", "--quiet", "--no-plots"]


@pytest.fixture(scope="module")
def discovered_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("disc") / "run"
    # seed 1: a run whose fast pi^a swings into the wall on rollout 1 (with these few steps some
    # seeds' pi^a swing up clear of it, and then nothing is discovered)
    r = subprocess.run([sys.executable, "-m", "pirem.train", PENDULUM, "--max-rollouts", "2", "--out", str(out),
                        "--seed", "1", *FAST], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    return out, r.stdout


@pytest.mark.slow
def test_rollout_2_is_pi_a_replanned_on_the_corrected_model(discovered_run):
    out, stdout = discovered_run
    assert "discovery after rollout 1" in stdout and "re-planned" in stdout
    found = json.loads((out / "discovery" / "after_01.json").read_text())
    assert [e["effect"] for e in found["accepted"]] == ["unilateral_spring"]
    assert 0.0 <= found["replan_model_success_rate"] <= 1.0 and "simulated rollouts" in stdout
    with np.load(out / "policies" / "pia_01.npz") as a, np.load(out / "policies" / "policy_02.npz") as b:
        assert all(np.array_equal(a[k], b[k]) for k in a.files)
    r1, r2 = np.load(out / "rollouts" / "rollout_01.npz"), np.load(out / "rollouts" / "rollout_02.npz")
    assert np.abs(r1["xa"] - r2["xa"]).max() > 1e-3, "rollout 2's nominal is the corrected model's"
    s = json.loads((out / "summary.json").read_text())
    assert [e["effect"] for e in s["discovered_effects"]] == ["unilateral_spring"]
    assert s["discovered_effects"][0]["after_rollout"] == 1 and s["discovery_time_s"] > 0
    assert s["simulation_time_s"] >= s["replan_time_s"] > 0
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert rows[0]["model_effects"] == [] and rows[1]["model_effects"][0].startswith("unilateral_spring on theta")


@pytest.mark.slow
def test_earlier_data_is_re_expressed_against_the_new_nominal(discovered_run):
    """The loop's data after the model change is every rollout's residual against the new nominal."""
    from pirem import loop, state
    from pirem.dataset import residual_data
    from pirem.predict import Nominal
    from pirem.runs import completed_rollouts

    out, _ = discovered_run
    done = completed_rollouts(str(out))
    r2 = np.load(out / "rollouts" / "rollout_02.npz")
    new = Nominal(jnp.asarray(r2["xa"]), jnp.asarray(r2["ua"]))
    setup = state.Setup(None, None, loop.METHODS["pirem"], None, None, None, new, None, None, 0.0, "rollout")
    X, Y = state.all_data(setup, [d["traj"] for d in done])
    X1, Y1 = residual_data(done[0]["traj"], new)
    np.testing.assert_array_equal(X[: len(X1)], X1)
    np.testing.assert_array_equal(Y[: len(Y1)], Y1)
    old = Nominal(jnp.asarray(np.load(out / "rollouts" / "rollout_01.npz")["xa"]), new.ua)
    assert np.abs(residual_data(done[0]["traj"], old)[0] - X1).max() > 1e-3


def test_the_video_ghost_uses_the_model_the_policy_was_planned_on(discovered_run):
    """Rollout 2's policy is pi^a re-planned on the corrected model: its ghost is that model's
    run of it, i.e. rollout 2's nominal, not the uncorrected model's."""
    from pirem import render

    out, _ = discovered_run
    run = render.load_run(str(out))
    r = np.load(out / "rollouts" / "rollout_02.npz")
    ghost = render.ghost_states(run, plants.load(PENDULUM), 2, r, "approx")
    np.testing.assert_allclose(ghost, r["xa"], atol=1e-9)


def test_the_elimination_refits_without_the_weakest_failing_effect(monkeypatch):
    """Rules 1-4 as a backward elimination: a spurious one-sided spring (drop-one gain -8.2) makes
    the tether's interval include 0 while both are fitted (cart-pole 50 N/m seed 3, rollout 1);
    left out and refitted, the spring alone passes. The diagnosis is replaced by its two answers."""
    spring = _entry("spring", "slider", 40.0, [0.0, 34.0])
    one_sided = _entry("unilateral_spring", "slider", -8.2, [0.5, 900.0])
    one_sided["params"]["side"] = "above"
    alone = _entry("spring", "slider", 400.0, [46.3, 56.3], value=50.4)
    calls = []

    def fake(prob, train, test, seed, log, with_gp, exclude):
        calls.append(set(exclude))
        effects = [alone] if ("unilateral_spring", "slider", "above", None, None) in exclude else [spring, one_sided]
        return type("D", (), {"report": {"effects": effects}})()

    monkeypatch.setattr(discovery, "diagnose", fake)
    prob = type("P", (), {"mj": None, "joints": ("slider",), "pos_idx": (0,)})()
    r1, r2 = (type("R", (), {"x": np.array([[-0.6, 0.0], [0.8, 0.0]])})() for _ in range(2))
    accepted, rejected = discovery.eliminate(prob, [r1, r2], [r2], seed=0)
    assert accepted == [alone] and calls == [set(), {("unilateral_spring", "slider", "above", None, None)}]
    assert [r["effect"] for r in rejected] == ["unilateral_spring"] and "drop-one" in rejected[0]["why"]


def test_the_improvement_starts_from_the_latest_or_the_best_rollouts_policy(tmp_path):
    """improve_from=latest (the paper) keeps the policy just run; best reads back the policy of the
    real rollout with the lowest cost (rollout 1's random controls do not count for PILCO)."""
    from types import SimpleNamespace

    import jax.numpy as jnp

    from pirem import runs
    from pirem.config import Config, Improve
    from pirem.loop import METHODS, improve_start
    from pirem.types import PolicyParams

    def params(v):   # an RBF policy of 2 centers on a 3-d state, every entry v
        return PolicyParams(jnp.full((2, 3), float(v)), jnp.full((3,), float(v)), jnp.full((2, 1), float(v)))

    rd = runs.RunDir.create(str(tmp_path / "run"), "pendulum", "pirem", 0)
    for n in (1, 2, 3):
        rd.write_npz(f"policies/policy_{n:02d}.npz", **params(n)._asdict())
    rows = tuple({"rollout": n, "real_cost": c} for n, c in ((1, 30.0), (2, 20.0), (3, 35.0)))

    def start(improve_from, method="pirem", rows=rows):
        setup = SimpleNamespace(cfg=Config(improve=Improve(start=improve_from)), method=METHODS[method], rundir=rd)
        return float(improve_start(setup, SimpleNamespace(params=params(3), rows=rows)).targets[0, 0])

    assert start("latest") == 3.0
    assert start("best") == 2.0
    cheap_random = ({"rollout": 1, "real_cost": 5.0},) + rows[1:]
    assert start("best", "pilco", cheap_random) == 2.0 and start("best", "pirem", cheap_random) == 1.0


def test_the_log_says_what_was_reported_and_left_out():
    """A diagnosis that accepts nothing says so, with each rejected effect's reason."""
    from pirem.replan import _none_accepted
    none = discovery.Finding([], [], 0.1, 0.1, 1.0)
    assert _none_accepted(none) == "no effect the data carries"
    why = "the data do not place it: the 95 % interval of rest_position [-33.88, 0.7141] is more than 2x the 1.44"
    left = discovery.Finding([], [{"effect": "spring", "joint": "shoulder", "why": why}], 0.1, 0.1, 1.0)
    assert _none_accepted(left) == f"nothing accepted; left to the residual GP: spring on shoulder ({why})"
