"""An analytic approximate model checked against the MJCF file it is used for.

The paper's models fix their conventions (θ = 0 hanging down, positive torque increasing θ, u the
force in N or N m on the actuated joint) while a user's file fixes its own: dm_control's cart-pole
stands its pole up at θ = 0 and drives the cart through a motor of gear 10. :func:`check` compares
the accelerations of MuJoCo (the file with its unmodeled parts inert) and of the analytic model at
a spread of states and controls; a disagreement is one line that names the likely cause — a hinge
turned by π at 0, a joint's axis reversed, the actuator's scale (its gear) — found by refitting
the comparison under each change of convention. A disagreement that no change of convention
explains is a warning, not a refusal: it may be physics the model leaves out and the file does not
mark (what PI-REM learns), or a constant read wrong.

Accelerations, not one control period of integration: they isolate the equations from the
integrators (RK4 substeps against MuJoCo's own), so the tolerance can be tight, and cost one
``mj_forward`` per state.
"""
from __future__ import annotations

import itertools
import warnings

import jax
import mujoco
import numpy as np

from pirem.errors import UserError

N_STATES = 64
TOL = 0.05          # median |a_model - a_mujoco| / median |a_mujoco|, per velocity coordinate
SPEED = 2.0         # rad/s or m/s: the velocities drawn
SLIDE_SPAN = 0.5    # m either side of qpos0 for a slide without a range


def drive_gain(mj: mujoco.MjModel, joint: str, path: str) -> float:
    """The generalized force on ``joint`` per unit ctrl of the actuator that drives it (a motor's
    gear times its gain). UserError when no actuator drives the joint or its force is not a fixed
    multiple of ctrl (a servo's feedback, a filter, a muscle): the analytic models take a force."""
    jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, joint)
    for a in range(mj.nu):
        if int(mj.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT) or int(mj.actuator_trnid[a, 0]) != jid:
            continue
        name = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"#{a}"
        fixed = int(mj.actuator_gaintype[a]) == int(mujoco.mjtGain.mjGAIN_FIXED)
        unbiased = int(mj.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_NONE)
        direct = int(mj.actuator_dyntype[a]) == int(mujoco.mjtDyn.mjDYN_NONE)
        if not (fixed and unbiased and direct):
            raise UserError(f"{path}: actuator '{name}' is not a motor (its force is not gear x gain x ctrl: a "
                            f"servo's feedback, a filter or a muscle), and the analytic models take the force "
                            f"on joint '{joint}'; make it a <motor>, or set pirem.approx to 'mjcf' (derived "
                            f"from this file, which simulates the actuator as it is)")
        return float(mj.actuator_gear[a, 0] * mj.actuator_gainprm[a, 0])
    raise UserError(f"{path}: no actuator drives joint '{joint}' (the analytic model's actuated joint); add "
                    f"<motor joint=\"{joint}\" ctrlrange=\"-5 5\"/>")


def _states(mj, model, u_max: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """(N_STATES, d) states and (N_STATES,) controls: hinges over a full turn, slides within their
    range (or SLIDE_SPAN of qpos0), velocities within +-SPEED, controls within +-u_max."""
    d = len(model.state_names)
    x = np.empty((N_STATES, d))
    for i, (j, kind) in enumerate(model.coords):
        jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, j)
        if kind == "vel":
            x[:, i] = rng.uniform(-SPEED, SPEED, N_STATES)
        elif int(mj.jnt_type[jid]) == int(mujoco.mjtJoint.mjJNT_HINGE):
            x[:, i] = rng.uniform(-np.pi, np.pi, N_STATES)
        else:
            q0 = float(mj.qpos0[mj.jnt_qposadr[jid]])
            lo, hi = (mj.jnt_range[jid] if mj.jnt_limited[jid] else (q0 - SLIDE_SPAN, q0 + SLIDE_SPAN))
            mid, half = 0.5 * (lo + hi), 0.4 * (hi - lo)
            x[:, i] = rng.uniform(mid - half, mid + half, N_STATES)
    return x, rng.uniform(-u_max, u_max, N_STATES)


def mujoco_accelerations(mj, plant_map, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(n, n_vel) MuJoCo's accelerations of the state's velocity coordinates (``plant_map``:
    pos_idx, pos_adr, vel_idx, vel_adr), every actuator given ctrl u."""
    pos_idx, pos_adr, vel_idx, vel_adr = plant_map
    data = mujoco.MjData(mj)
    out = np.empty((len(x), len(vel_idx)))
    for k in range(len(x)):
        mujoco.mj_resetData(mj, data)
        data.qpos[pos_adr] = x[k, pos_idx]
        data.qvel[vel_adr] = x[k, vel_idx]
        data.ctrl[:] = u[k]
        mujoco.mj_forward(mj, data)
        out[k] = data.qacc[vel_adr]
    return out


def model_accelerations(model, params, x: np.ndarray, u: np.ndarray, vel_idx) -> np.ndarray:
    xdot = jax.jit(jax.vmap(model.dynamics, in_axes=(None, 0, 0)))(params, x, u)   # one program, not one per operation
    return np.asarray(xdot)[:, vel_idx]


def mismatch(a_model: np.ndarray, a_mj: np.ndarray) -> np.ndarray:
    """Per velocity coordinate: median |a_model - a_mujoco| / median |a_mujoco| (medians, so a
    few states in contact or at a limit do not decide)."""
    return np.median(np.abs(a_model - a_mj), axis=0) / np.maximum(np.median(np.abs(a_mj), axis=0), 1e-9)


def check(mj, plant_map, model, params, u_max: float, path: str, seed: int = 0) -> None:
    """When the analytic model's accelerations differ from MuJoCo's on the file (``mj``: its
    unmodeled parts inert) by more than TOL: UserError (one line) naming the change of convention
    that makes them agree; a warning when none does (physics the model leaves out, unmarked --
    what PI-REM is for -- or a constant it reads wrong)."""
    gain = drive_gain(mj, model.actuated, path)
    rng = np.random.default_rng(seed)
    x, u = _states(mj, model, u_max, rng)
    vel_idx = plant_map[2]
    a_mj = mujoco_accelerations(mj, plant_map, x, u)
    a_model = model_accelerations(model, params, x, u, vel_idx)
    err = mismatch(a_model, a_mj)
    if np.all(err <= TOL):
        return
    worst = int(np.argmax(err))
    k = int(np.argmax(np.abs(a_mj[:, worst])))
    name = model.state_names[vel_idx[worst]]
    seen = (f"at {', '.join(f'{n} {v:+.2f}' for n, v in zip(model.state_names, x[k]))}, u {u[k]:+.2f}: "
            f"d/dt {name} is {a_mj[k, worst]:+.3g} in MuJoCo, {a_model[k, worst]:+.3g} in the model")
    cause = _likely_cause(gain, plant_map, model, params, x, u, a_mj)
    where = (f"{path}: the analytic model '{model.name}' does not describe this file "
             f"({err[worst]:.0%} off on {name}; {seen})")
    if cause is None:   # physics the model leaves out (PI-REM's premise) or a constant: said, not refused
        warnings.warn(f"{where}: no change of convention (a hinge turned at 0, an axis reversed, the control "
                      f"scaled) makes it fit; if that is physics the model leaves out, mark it in pirem.unmodeled "
                      f"(then this check leaves it out); else check the constants the model reads (masses, "
                      f"lengths, inertias, damping, gravity)", UserWarning, stacklevel=3)
        return
    raise UserError(f"{where}: {cause}")


def _likely_cause(gain: float, plant_map, model, params, x, u, a_mj) -> str | None:
    """The convention change that makes the model fit, with the fewest changes: hinges turned by
    pi at 0, joints' axes reversed, the control scaled; None when none does. Changes that fit equally
    (reversing a cart's rail or its pole's hinge flips the same coupling) are named together."""
    fits = []
    hinges = [j for j in model.joints if j not in model.slide_joints]
    for turn in itertools.product((False, True), repeat=len(hinges)):
        for flip in itertools.product((False, True), repeat=len(model.joints)):
            err, scale = _fit(model, params, plant_map, x, u, a_mj, dict(zip(hinges, turn)),
                              dict(zip(model.joints, flip)))
            fits.append((err, sum(turn) + sum(flip), turn, flip, scale))
    ok = [f for f in fits if f[0] <= TOL]
    if not ok:
        return None
    fewest = min(f[1] for f in ok)
    ways = [_fixes(gain, model, hinges, turn, flip, scale) for _, n, turn, flip, scale in ok if n == fewest]
    common = [f for f in ways[0] if all(f in w for w in ways)]
    alts = list(dict.fromkeys(" and ".join(f for f in w if f not in common) for w in ways))
    parts = common + ([" — or, equally, ".join(alts)] if any(alts) else [])
    return "; ".join(parts) + "; or set pirem.approx to 'mjcf' (derived from this file)"


def _fit(model, params, plant_map, x, u, a_mj, turn: dict, flip: dict) -> tuple[float, float]:
    """The mismatch, and the control's scale fitted by least squares, of the model on MuJoCo's
    states with the hinges in ``turn`` turned by pi and the joints in ``flip`` reversed."""
    vel_idx = list(plant_map[2])
    names = model.state_names
    xm, sign_a = x.copy(), np.ones(len(vel_idx))
    for j, t in turn.items():
        if t:
            xm[:, names.index(model.position_of(j))] += np.pi
    for j, f in flip.items():
        if f:
            for c in (model.position_of(j), model.velocity_of(j)):
                xm[:, names.index(c)] *= -1.0
            sign_a[vel_idx.index(names.index(model.velocity_of(j)))] = -1.0
    u_sign = -1.0 if flip[model.actuated] else 1.0
    a0 = model_accelerations(model, params, xm, 0.0 * u, vel_idx) * sign_a
    a1 = model_accelerations(model, params, xm, u_sign * u, vel_idx) * sign_a - a0
    scale = float(np.sum(a1 * (a_mj - a0)) / max(np.sum(a1 * a1), 1e-12))
    return float(np.max(mismatch(a0 + scale * a1, a_mj))), scale


def _fixes(gain: float, model, hinges, turn, flip, scale) -> list[str]:
    fixes = []
    for j, t in zip(hinges, turn):
        if t:
            fixes.append(f"joint '{j}' is at 0 with its pendulum standing up where the model's hangs down: turn the "
                         f"body by pi so it hangs at qpos 0 (and the task's start and goal by pi)")
    for j, f in zip(model.joints, flip):
        if f:
            fixes.append(f"joint '{j}''s axis is reversed against the model's (positive "
                         f"{'force moves the cart along +x' if j in model.slide_joints else 'torque raises the angle'}"
                         f"): negate it")
    if abs(scale - 1.0) > TOL:
        why = f"gear x gain {gain:.3g}" if abs(scale - gain) <= TOL * abs(gain) else "a gain the model does not see"
        fixes.append(f"the actuator delivers {scale:.3g} x its ctrl ({why}) where the model takes ctrl as the force "
                     f"on '{model.actuated}': set gear=\"1\" and scale the ctrlrange by {scale:.3g}")
    return fixes
