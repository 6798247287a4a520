"""Samples the fit cannot use, found before it: transitions where an MJCF model's actuator is at
its force limit, or a joint is at its range limit or in contact.

There the step is not the smooth function of the state and command that the effects'
linearized fit assumes (a saturated servo does not pass a late or a scaled command on; a limit's
or a contact's soft constraint has parameters nobody measured), and a small error in where the
limit lies looks like a large force. Such transitions are left out of the fit (the held-out
scoring still simulates them, with MuJoCo's own limits) and reported.
"""
from __future__ import annotations

import mujoco
import numpy as np

from pirem.diagnose.problem import Problem, Transitions
from pirem.errors import UserError

_LIMITS = (int(mujoco.mjtConstraint.mjCNSTR_LIMIT_JOINT), int(mujoco.mjtConstraint.mjCNSTR_LIMIT_TENDON))
_CONTACTS = tuple(int(c) for c in (mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS,
                                   mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL,
                                   mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC))


def flags(prob: Problem, x: np.ndarray, u: np.ndarray, ctrl: np.ndarray | None = None,
          margin: np.ndarray | None = None, act: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per sample (n,) booleans: ``force_limit:ACTUATOR`` (the actuator's force, computed from the
    state and its ctrl, reaches its forcerange), ``joint_limit`` and ``contact`` (an active
    constraint of that type at the state). Empty for an analytic model (no limits it models).
    ``ctrl``: (n, n_actuators) what the actuators receive instead of the clamped commands (the
    command path of a corrected model, :func:`pirem.diagnose.command.commanded`); ``margin``:
    (n_actuators,) a force within that of the limit counts as at it (:func:`force_margins`)."""
    if prob.mj is None:
        return {}
    mj, st = prob.mj, prob.steps
    free = mj.__copy__()
    free.actuator_forcelimited[:] = 0
    data, data_free = mujoco.MjData(mj), mujoco.MjData(free)
    limited = np.flatnonzero(mj.actuator_forcelimited)
    out = {f"force_limit:{prob.actuators[a] or 'u'}": np.zeros(len(x), bool) for a in limited}
    out["joint_limit"], out["contact"] = np.zeros(len(x), bool), np.zeros(len(x), bool)
    if ctrl is None:
        ctrl = np.stack([prob.actuator_input(u, a) for a in prob.actuators], axis=1).reshape(len(x), -1)
    for i in range(len(x)):
        for d, m in ((data, mj), (data_free, free)):
            d.qpos[st.qpos_adr], d.qvel[st.dofs] = x[i, st.pos_idx], x[i, st.vel_idx]
            if m.nu:
                d.ctrl[:] = ctrl[i]
            if act is not None and m.na:
                d.act[:] = act[i]
        mujoco.mj_forward(mj, data)
        if limited.size:
            mujoco.mj_forward(free, data_free)
            f = data_free.actuator_force[limited]
            lo, hi = mj.actuator_forcerange[limited, 0], mj.actuator_forcerange[limited, 1]
            pad = 1e-9 * np.maximum(np.abs(lo), np.abs(hi)) + (0.0 if margin is None else margin[limited])
            at = (f <= lo + pad) | (f >= hi - pad)
            for a, hit in zip(limited, at):
                out[f"force_limit:{prob.actuators[a] or 'u'}"][i] = hit
        types = data.efc_type[:data.nefc]
        out["joint_limit"][i] = bool(np.isin(types, _LIMITS).any())
        out["contact"][i] = bool(np.isin(types, _CONTACTS).any())
    return out


def _settling(prob: Problem, tr: Transitions) -> np.ndarray | None:
    """(n,) the transitions within five time constants of a recording's start on a model with
    filtered actuators: their activation is rebuilt from the first command held (steady state),
    which the system may not have been in; None without filters."""
    if prob.mj is None or not prob.mj.na:
        return None
    tau = float(np.max(prob.mj.actuator_dynprm[prob.mj.actuator_actadr >= 0, 0]))
    start = {int(i): float(tr.t[tr.traj == i].min()) for i in np.unique(tr.traj)}
    return np.array([t - start[int(i)] < 5.0 * tau for t, i in zip(tr.t, tr.traj)])


def force_margins(prob: Problem, tr: Transitions) -> np.ndarray:
    """(n_actuators,) three standard deviations of the force noise a servo's feedback makes of
    the measurement noise (|bias_1| sigma_q + |bias_2| sigma_q_dot, through its joint): near its
    force limit a noisy measured state saturates it in the prediction but not in the plant (or
    the reverse), a bias of the step no effect of the vocabulary has."""
    from pirem.diagnose.problem import robust_sigma

    out = np.zeros(len(prob.actuators))
    if prob.mj is None:
        return out
    for a, name in enumerate(prob.actuators):
        joint = prob.actuator_joint(name)
        if joint is None:
            continue
        j = prob.joints.index(joint)
        sq = float(robust_sigma(tr.r[:, prob.pos_idx[j]][:, None])[0]) / np.sqrt(2.0)
        sv = float(robust_sigma(np.diff(tr.x0[:, prob.vel_idx[j]])[:, None])[0]) / np.sqrt(2.0)
        gear = abs(float(prob.mj.actuator_gear[a, 0]))
        bias = np.abs(prob.mj.actuator_biasprm[a, 1:3])
        out[a] = 3.0 * gear * gear * (bias[0] * sq + bias[1] * sv)
    return out


def usable(prob: Problem, tr: Transitions, names: list[str]) -> tuple[Transitions, dict]:
    """The transitions flagged (:func:`flags`) at neither end nor at the midpoint of the measured
    states (a servo that saturates within the sample), and the report's entry: per flag
    the transitions left out and in which recordings. UserError (one line) when none is left."""
    x1 = 2.0 * tr.xm - tr.x0
    margin = force_margins(prob, tr)
    f0, fm, f1 = (flags(prob, x, tr.u, margin=margin, act=tr.act) for x in (tr.x0, tr.xm, x1))
    bad = np.zeros(len(tr.t), bool)
    report = {}
    settling = _settling(prob, tr)
    if settling is not None:
        f0["activation_settling"] = fm["activation_settling"] = f1["activation_settling"] = settling
    for key in f0:
        hit = f0[key] | fm[key] | f1[key]
        if hit.any():
            report[key] = {"transitions": int(hit.sum()), "of": int(len(hit)),
                           "recordings": sorted({names[int(i)] for i in np.unique(tr.traj[hit])})}
        bad |= hit
    for key in (k for k in f0 if k.startswith("force_limit:")):
        for i in np.unique(tr.traj):
            m = tr.traj == i
            if (f0[key][m] | fm[key][m] | f1[key][m]).all():
                raise UserError(f"{names[int(i)]}: actuator {key.partition(':')[2]} is at its force limit "
                                f"(forcerange) throughout the recording, so it says nothing about the model; "
                                f"record with a smaller excitation or leave it out")
    if bad.all():
        why = ", ".join(report) or "flagged"
        raise UserError(f"--train: every training transition is at an actuator's force limit or a joint's limit or "
                        f"in contact ({why}); the fit needs samples away from them: record with a smaller excitation")
    if not bad.any():
        return tr, report
    keep = ~bad
    return Transitions(*(a[keep] if isinstance(a, np.ndarray) else a for a in tr)), report


def saturated_after(prob: Problem, tr: Transitions, effs) -> np.ndarray:
    """(n,) the transitions at which the corrected model's actuators (their command path
    changed by the effects) reach a force limit at either end: the residual analysis sets them
    aside, as the fit did the approximate model's."""
    from pirem.diagnose.command import commanded

    if prob.mj is None or not prob.mj.actuator_forcelimited.any():
        return np.zeros(len(tr.t), bool)
    ctrl = commanded(prob, effs, tr.u, tr.u_hist, tr.dt)
    x1 = 2.0 * tr.xm - tr.x0
    out = np.zeros(len(tr.t), bool)
    margin = force_margins(prob, tr)
    for f in (flags(prob, x, tr.u, ctrl, margin, tr.act) for x in (tr.x0, tr.xm, x1)):
        for key, hit in f.items():
            if key.startswith("force_limit:"):
                out |= hit
    return out
