"""pirem.diagnose.multistep: an effect too weak for the one-step criterion, taken on the
open-loop (multi-step) errors of the training and held-out recordings and sized on the
training ones; an alternative the held-out recordings prefer is swapped in; a mismatch outside
the vocabulary is not named. The references: the concealed parameter (benchmarks/hidden_more's
single 4 s closed-loop recordings of the cart-pole, seeds chosen so that the one-step BIC gain
is under its threshold), and a grid over the parameter of the same open-loop objective."""
import os
import sys

import mujoco
import numpy as np
import pytest
from support import hidden

from pirem import diagnose, effects as fx, recordings
from pirem.diagnose import multistep
from pirem.diagnose.criteria import BIC_MIN
from pirem.diagnose.heldout import multistep_error

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FRICTION = 0.0227   # N m on the pole's hinge: 2.3 % of the cart-pole's motor range, seed 5000's miss


def _hidden_more():
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import hidden_more
    return hidden_more


def _single(work, seed, real, truth):
    """One 4 s closed-loop recording of the cart-pole to fit, another to score; the report and the
    loaded recordings."""
    case = _hidden_more()._analytic_case("single", "cartpole", real, truth, single=True)
    train, test = case.write(str(work), seed)
    prob = diagnose.resolve_approx("cartpole")
    load = lambda d: recordings.load_dir(d, prob.model.state_names, "rec", prob.controls)  # noqa: E731
    logs = []
    dg = diagnose.diagnose(prob, load(train), load(test), seed=0, log=logs.append, with_gp=False)
    return dg, prob, load(train), load(test), logs


def _friction(work, seed):
    pl = hidden.base_plant("cartpole")
    eff = (hidden.Hidden("coulomb_friction", "hinge", {"force": FRICTION}),)
    return _single(work, seed, lambda mj: hidden.apply(pl, eff),
                   [("coulomb_friction", "hinge", {"force": FRICTION}, "")])


def _candidate(rep, label):
    return next(c for c in rep["candidates"] if c["hypothesis"] == label)


def test_a_weak_effect_is_taken_on_multi_step_evidence_and_sized_on_it(tmp_path):
    """Seed 0: the friction's one-step BIC gain is under BIC_MIN, so the selection takes nothing;
    its open-loop errors name it. Sized on the training recording's open-loop error it is within
    10 % of the truth and inside its interval, and it is the minimum of that error over a grid of
    the force (0.5-1.5 x the estimate, 41 points), to the grid's step."""
    dg, prob, train, test, logs = _friction(tmp_path, 0)
    rep = dg.report
    assert _candidate(rep, "coulomb_friction on hinge")["bic_gain"] < BIC_MIN
    assert [e["effect"] for e in rep["effects"]] == ["coulomb_friction"], logs
    e = rep["effects"][0]
    ms = e["evidence"]["multi_step"]
    assert ms["train_after"] < 0.8 * ms["train_before"] and ms["heldout_after"] < 0.8 * ms["heldout_before"]
    force = e["params"]["force"]
    lo, hi = e["interval_95"]["force"]
    assert abs(force - FRICTION) < 0.1 * FRICTION and lo <= FRICTION <= hi, (force, lo, hi)
    assert rep["fit"]["after"] < 0.5 * rep["fit"]["before"]
    tried = [line for line in logs if "multi-step evidence for" in line]   # the log says what it weighed
    assert all("training" in line and "held-out" in line and "structure" in line for line in tried)
    assert any(line.startswith("  multi-step evidence for coulomb_friction") and line.endswith(": taken") for line in tried)
    # the grid reference: the open-loop training error against the force, the rest as fitted
    eff = dg.effects[0]
    scale = np.linspace(0.5, 1.5, 41)
    errs = [multistep_error(prob, train, [eff._replace(coef=tuple(c * s for c in eff.coef))]) for s in scale]
    assert abs(scale[int(np.argmin(errs))] - 1.0) <= 0.025 + 1e-12, list(zip(scale, errs))


def test_refit_moves_an_effect_to_its_open_loop_optimum(tmp_path):
    """From half, and from twice, the truth, ``refit`` reaches the same force (to 1 %), inside its
    own interval, whose open-loop error is no higher than at the truth."""
    dg, prob, train, _, _ = _friction(tmp_path, 0)
    eff = dg.effects[0]
    truth = eff._replace(coef=(FRICTION / eff.nl,))
    found = []
    for s in (0.5, 2.0):
        out, ivs = multistep.refit(prob, train, [truth._replace(coef=(s * truth.coef[0],))], [0])
        found.append(fx.params(out[0])["force"])
        assert "force" in ivs[0] and ivs[0]["force"][0] < found[-1] < ivs[0]["force"][1]
    assert max(found) - min(found) < 0.01 * FRICTION, found
    assert multistep_error(prob, train, out) <= multistep_error(prob, train, [truth]) + 1e-12


def test_an_alternative_the_held_out_recordings_prefer_is_swapped_in(tmp_path):
    """Seed 5: one-step, viscous damping leads the friction by a fraction of a BIC unit and
    passes BIC_MIN; the held-out recording prefers the friction beyond its noise. The report
    names the friction (within 10 %), and says why the damping went."""
    dg, _, _, _, logs = _friction(tmp_path, 5)
    rep = dg.report
    assert _candidate(rep, "viscous_damping on hinge")["bic_gain"] > _candidate(rep, "coulomb_friction on hinge")["bic_gain"]
    assert [e["effect"] for e in rep["effects"]] == ["coulomb_friction"], logs
    assert abs(rep["effects"][0]["params"]["force"] - FRICTION) < 0.1 * FRICTION
    assert rep["effects"][0]["evidence"]["replaces"]["effect"] == "viscous_damping"
    assert any(r["effect"] == "viscous_damping" and "held-out" in r["why"] for r in rep["rejected"])


def test_a_periodic_disturbance_is_flagged_and_not_named_on_multi_step_evidence(tmp_path):
    """A disturbance torque of 12 % of u_max at 0.5 Hz on the cart, one 4 s recording: the
    residual keeps its structure under every candidate the multi-step evidence tries, so nothing
    is named and the mismatch stays flagged."""
    u_max = float(hidden.base_plant("cartpole").task.u_max[0])

    def real(mj):
        dof = mj.jnt_dofadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, "slider")]

        def applied(d):
            q = np.zeros(mj.nv)
            q[dof] = 0.12 * u_max * np.sin(2 * np.pi * 0.5 * d.time + 0.7)
            return q
        return mj, applied

    dg, _, _, _, logs = _single(tmp_path, 3, real, [])
    rep = dg.report
    assert rep["effects"] == [], logs
    assert rep["unexplained"] or rep["mismatch"]


@pytest.mark.slow
def test_without_held_out_recordings_no_candidate_is_taken_on_multi_step_evidence(tmp_path):
    """As after a training run's first rollout, the held-out recordings are the training ones:
    the rule has nothing to confirm a candidate with and tries none (seed 0's friction stays
    unnamed, under BIC_MIN)."""
    _, prob, train, _, _ = _friction(tmp_path, 0)
    logs = []
    rep = diagnose.diagnose(prob, train, train, seed=0, log=logs.append, with_gp=False).report
    assert not any("multi-step evidence" in line for line in logs), logs
    assert all("multi_step" not in e["evidence"] for e in rep["effects"])


def test_what_separates_a_constant_torque_from_a_friction_names_no_state_for_the_constant():
    """dm_control's cart-pole with a pole friction, one 4 s recording turning one way: a constant
    torque and the friction explain it equally; the advice says the constant follows nothing."""
    from pirem.diagnose.equivalent import separate_by, signal
    from pirem.diagnose.selection import Spec
    const, fric = Spec("constant_force", "hinge"), Spec("coulomb_friction", "hinge", 1.0)
    assert signal(const) == "nothing (it is constant)" and signal(fric) == "velocity"
    assert separate_by(const, fric).startswith("constant_force on hinge is constant, coulomb_friction on hinge "
                                               "follows the velocity of hinge")
