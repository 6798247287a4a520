r"""The physics an approximate model may leave out, as generalized forces on one joint.

Each effect adds a force Q(q, q_dot, u) to the equation of motion of one joint
(N m on a hinge, N on a slide; q in rad or m). Written as
Q = sum_i theta_i * f_i(q, q_dot, u; nl) -- linear in the coefficients theta
for a fixed nonlinear parameter nl (the unilateral spring's position; Coulomb
friction's level F, because stuck phases clip at it; its coefficient is then a
scale ~1 and the force is coef x F) -- so that fitting is linear least squares,
with nl searched on a grid:

=====================  ==========================================  ===================================
effect                 Q                                           params
=====================  ==========================================  ===================================
spring                 -k (q - q0)                                 stiffness k > 0, rest_position q0
unilateral_spring      -k (q - q_w) beyond q_w ("above": q > q_w;  stiffness k > 0, position q_w, side
                       "below": q < q_w), 0 before it
viscous_damping        -c q_dot                                    coefficient c > 0
coulomb_friction       -F tanh(q_dot / eps), eps = 0.05 (moving);    force F > 0
                       while stuck, whatever holds the joint, up to F
quadratic_drag         -c q_dot |q_dot|                            coefficient c > 0
actuator_gain          (g - 1) u  (delivered = g x commanded)      gain g > 0 (the actuated joint only)
constant_force         F                                           force F
=====================  ==========================================  ===================================

``mjcf`` writes each as the change to make in an MJCF so a simulator has it too.
"""
from __future__ import annotations

import json
import os
from typing import NamedTuple

import jax.numpy as jnp
import mujoco
import numpy as np
from jax.scipy.special import ndtr as jax_ndtr
from scipy.special import ndtr as scipy_ndtr

from pirem import approx
from pirem.errors import UserError

COULOMB_EPS = 0.05   # rad/s or m/s: the velocity over which Coulomb friction's sign is smoothed
KINDS = ("spring", "unilateral_spring", "viscous_damping", "coulomb_friction", "quadratic_drag",
         "actuator_gain", "constant_force", "parameter", "deadzone", "actuator_delay")
ACTUATOR_KINDS = ("actuator_gain", "deadzone", "actuator_delay")   # effects of one actuator
NOT_FORCES = ("parameter", "actuator_delay")   # a constant of the model; a function of earlier controls


class Effect(NamedTuple):
    """One fitted effect: kind, the joint it acts on, its coefficients and nonlinear parameter."""

    kind: str
    joint: str
    coef: tuple          # the linear coefficients theta
    nl: float | None = None      # unilateral_spring: position q_w
    side: str | None = None      # unilateral_spring: "above" | "below"
    actuator: str | None = None  # actuator_gain: the actuator ("" for a model's only, unnamed one)
    param: str | None = None     # parameter: the model constant (``m``, ``l``; ``BODY.mass``, ``JOINT.armature``)
    nominal: float | None = None  # parameter: its value in the model; coef = (value - nominal,)


def n_coef(kind: str) -> int:
    """Linear coefficients: a spring's two, none for a delay (its delay is its nonlinear parameter)."""
    return {"spring": 2, "actuator_delay": 0}.get(kind, 1)


def has_nl(kind: str) -> bool:
    """Whether the effect has a nonlinear parameter searched on a grid."""
    return kind in ("unilateral_spring", "coulomb_friction", "deadzone", "actuator_delay")


def lower_bounds(kind: str) -> list[float]:
    """Sign constraints of the coefficients (physical effects only)."""
    return {"spring": [0.0, -np.inf], "constant_force": [-np.inf], "actuator_gain": [-1.0],
            "parameter": [-np.inf], "actuator_delay": []}.get(kind, [0.0])


def param_unit(name: str) -> str:
    """The unit of a model constant, by its name."""
    if name.endswith(".armature") or name == "I":
        return "kg m^2"
    if name.endswith(".mass") or name in ("m", "m_c", "m_p"):
        return "kg"
    return {"l": "m", "g": "m/s^2"}.get(name, "")


def _relu_expected(d, s, xp):
    """E[max(0, d + n)], n ~ N(0, s^2): the one-sided spring's penetration seen through a noisy
    measurement of the position (s = 0: max(0, d))."""
    if s is None or s <= 0:
        return xp.maximum(d, 0.0)
    z = d / s
    cdf = scipy_ndtr(z) if xp is np else jax_ndtr(z)
    return d * cdf + s * xp.exp(-0.5 * z * z) / np.sqrt(2.0 * np.pi)


def features(kind: str, q, qd, u, nl=None, side=None, xp=jnp, smooth=None):
    """(n, n_coef) features f_i of Q = sum_i theta_i f_i. ``smooth``: the std of the measurement
    noise on q; the unilateral spring's feature is then its expectation given the measured q,
    which removes the errors-in-variables bias of a barely touched spring (the force is the
    hard law in simulation, smooth = None)."""
    one = xp.ones_like(q)
    if kind == "spring":
        return xp.stack([-q, one], axis=-1)
    if kind == "unilateral_spring":
        d = q - nl
        f = -_relu_expected(d, smooth, xp) if side == "above" else _relu_expected(-d, smooth, xp)
        return f[..., None]
    if kind == "viscous_damping":
        return (-qd)[..., None]
    if kind == "coulomb_friction":
        return (-nl * xp.tanh(qd / COULOMB_EPS))[..., None]
    if kind == "quadratic_drag":
        return (-qd * xp.abs(qd))[..., None]
    if kind == "actuator_gain":
        return u[..., None] * one[..., None]
    if kind == "actuator_delay":   # no coefficient: the force is the delayed control's (problem.delay_forces)
        return xp.zeros(q.shape + (0,))
    if kind == "deadzone":   # the actuator's force u_f gives u_f - clip(u_f, -w, w): Q = -clip(u_f, -w, w)
        return (-xp.clip(u, -nl, nl))[..., None] * one[..., None]
    if kind == "constant_force":
        return one[..., None]
    raise KeyError(kind)


def force(e: Effect, q, qd, u, xp=jnp, smooth=None):
    """Q of one effect."""
    f = features(e.kind, q, qd, u, e.nl, e.side, xp=xp, smooth=smooth)
    return f @ xp.asarray(e.coef, dtype=f.dtype)


def params(e: Effect) -> dict:
    """The effect's physical parameters, in SI units."""
    c = e.coef
    if e.kind == "spring":
        return {"stiffness": float(c[0]), "rest_position": float(c[1] / c[0]) if c[0] else float("nan")}
    if e.kind == "unilateral_spring":
        return {"stiffness": float(c[0]), "position": float(e.nl), "side": e.side}
    if e.kind in ("viscous_damping", "quadratic_drag"):
        return {"coefficient": float(c[0])}
    if e.kind == "coulomb_friction":
        return {"force": float(c[0] * e.nl)}
    if e.kind == "actuator_gain":
        return {"gain": float(1.0 + c[0])}
    if e.kind == "deadzone":
        return {"width": float(e.nl), "fraction": float(c[0])}
    if e.kind == "actuator_delay":
        return {"delay_s": float(e.nl)}
    if e.kind == "parameter":
        return {"name": e.param, "value": float(e.nominal + c[0]), "nominal": float(e.nominal)}
    return {"force": float(c[0])}


def from_params(kind: str, joint: str, p: dict, actuator: str | None = None) -> Effect:
    """The inverse of :func:`params` (e.g. an effect read back from report.json; ``actuator``:
    its ``actuator`` entry)."""
    if kind == "spring":
        return Effect(kind, joint, (float(p["stiffness"]), float(p["stiffness"]) * float(p["rest_position"])))
    if kind == "unilateral_spring":
        if p.get("side") not in ("above", "below"):
            raise ValueError("unilateral_spring needs side 'above' or 'below'")
        return Effect(kind, joint, (float(p["stiffness"]),), float(p["position"]), p["side"])
    if kind in ("viscous_damping", "quadratic_drag"):
        return Effect(kind, joint, (float(p["coefficient"]),))
    if kind == "coulomb_friction":
        return Effect(kind, joint, (1.0,), float(p["force"]))
    if kind == "actuator_gain":
        return Effect(kind, joint, (float(p["gain"]) - 1.0,), actuator=actuator or "")
    if kind == "deadzone":
        return Effect(kind, joint, (float(p.get("fraction", 1.0)),), float(p["width"]), actuator=actuator or "")
    if kind == "actuator_delay":
        return Effect(kind, joint, (), float(p["delay_s"]), actuator=actuator or "")
    if kind == "constant_force":
        return Effect(kind, joint, (float(p["force"]),))
    if kind == "parameter":
        return Effect(kind, joint, (float(p["value"]) - float(p["nominal"]),), param=str(p["name"]),
                      nominal=float(p["nominal"]))
    raise KeyError(kind)


def units(kind: str, slide: bool, param: str | None = None) -> dict:
    f, q = ("N", "m") if slide else ("N m", "rad")
    if kind == "parameter":
        return {"value": param_unit(param or ""), "nominal": param_unit(param or "")}
    return {"spring": {"stiffness": f"{f}/{q}", "rest_position": q},
            "unilateral_spring": {"stiffness": f"{f}/{q}", "position": q},
            "viscous_damping": {"coefficient": f"{f} s/{q}"},
            "coulomb_friction": {"force": f},
            "quadratic_drag": {"coefficient": f"{f} s^2/{q}^2"},
            "actuator_gain": {"gain": "1"},
            "deadzone": {"width": f, "fraction": "1"},
            "actuator_delay": {"delay_s": "s"},
            "constant_force": {"force": f}}[kind]


def mjcf(e: Effect, joint_damping: float = 0.0) -> str:
    """The same physics as an MJCF change."""
    p, j = params(e), e.joint
    if e.kind == "spring":
        return f'<joint name="{j}" stiffness="{p["stiffness"]:.4g}" springref="{p["rest_position"]:.4g}"/>'
    if e.kind == "unilateral_spring":
        lo, hi = ("-1e6", f'{p["position"]:.4g}') if e.side == "above" else (f'{p["position"]:.4g}', "1e6")
        return (f'<tendon><fixed name="{j}_stop" stiffness="{p["stiffness"]:.4g}" springlength="{lo} {hi}">'
                f'<joint joint="{j}" coef="1"/></fixed></tendon>  (a spring acting only beyond {p["position"]:.4g})')
    if e.kind == "viscous_damping":
        return (f'<joint name="{j}" damping="{joint_damping + p["coefficient"]:.4g}"/>  '
                f'(the model\'s {joint_damping:.4g} plus {p["coefficient"]:.4g})')
    if e.kind == "coulomb_friction":
        return f'<joint name="{j}" frictionloss="{p["force"]:.4g}"/>'
    if e.kind == "quadratic_drag":
        return (f"no MJCF attribute: add qfrc_applied[dof of '{j}'] = -{p['coefficient']:.4g} * qvel * |qvel| "
                f"before each mj_step (or a passive-force plugin)")
    if e.kind == "actuator_gain":
        name = f' name="{e.actuator}"' if e.actuator else ""
        return f'<motor{name} joint="{j}" gear="{p["gain"]:.4g}"/>  (multiply the actuator\'s gear by {p["gain"]:.4g})'
    if e.kind == "actuator_delay":
        return (f"no MJCF attribute: the control reaches the actuator{' ' + e.actuator if e.actuator else ''} "
                f"{p['delay_s']:.4g} s late (delay ctrl by that before each mj_step, e.g. mujoco.sysid's apply_delay)")
    if e.kind == "deadzone":
        return (f"no MJCF attribute: a dead band of the actuator{' ' + e.actuator if e.actuator else ''}: "
                f"its force u_f becomes sign(u_f) max(|u_f| - {p['width']:.4g}, 0) (filter ctrl before each mj_step)")
    if e.kind == "parameter":
        name, _, attr = e.param.partition(".")
        if attr == "mass":
            return f'<body name="{name}"> ... <inertial mass="{p["value"]:.4g}" .../>  (inertia scaled with it)'
        if attr:
            return f'<joint name="{name}" {attr}="{p["value"]:.4g}"/>'
        return (f"the approximate model's constant {name} = {p['value']:.4g} (it read {p['nominal']:.4g} from "
                f"the MJCF or the paper)")
    return f"no MJCF attribute: add qfrc_applied[dof of '{j}'] = {p['force']:.4g} (a constant generalized force)"


# the effects an MjModel's own arrays can hold (a compiled model takes no new elements)
IN_MJMODEL = ("spring", "viscous_damping", "coulomb_friction", "actuator_gain", "parameter")


def mjmodel_params(mj) -> dict:
    """The constants of an MjModel the ``parameter`` effect may find wrong: ``BODY.mass`` of every
    named body with mass, ``JOINT.armature`` of every hinge or slide joint. (Damping and gear are
    the viscous_damping and actuator_gain effects.)"""
    out = {}
    for b in range(1, mj.nbody):
        name = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_BODY, b)
        if name and mj.body_mass[b] > 0:
            out[f"{name}.mass"] = float(mj.body_mass[b])
    for j in range(mj.njnt):
        name = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_JOINT, j)
        if name:
            out[f"{name}.armature"] = float(mj.dof_armature[mj.jnt_dofadr[j]])
    return out


def set_param(mj, name: str, value: float) -> None:
    """Set an MjModel constant of :func:`mjmodel_params` in place (a body's inertia scales with its mass)."""
    elem, _, attr = name.partition(".")
    if attr == "mass":
        b = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, elem)
        mj.body_inertia[b] *= value / mj.body_mass[b]
        mj.body_mass[b] = value
    elif attr == "armature":
        mj.dof_armature[mj.jnt_dofadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, elem)]] = value
    else:
        raise KeyError(name)


def corrected_mjmodel(mj, effs: list[Effect]):
    """A copy of the MjModel ``mj`` with the effects in its arrays (:data:`IN_MJMODEL`): a spring
    adds to the joint's stiffness (its reference moved so that both springs' forces add), damping
    and dry friction add to the dof's, a gain multiplies the gear of the actuators on the joint."""
    out = mj.__copy__()
    for e in effs:
        if e.kind not in IN_MJMODEL:
            raise ValueError(f"{e.kind} on {e.joint} is not an MjModel attribute")
        jid = mujoco.mj_name2id(out, mujoco.mjtObj.mjOBJ_JOINT, e.joint)
        dof, p = out.jnt_dofadr[jid], params(e)
        if e.kind == "spring":
            k0, r0 = float(out.jnt_stiffness[jid]), float(out.qpos_spring[out.jnt_qposadr[jid]])
            k = k0 + p["stiffness"]
            out.qpos_spring[out.jnt_qposadr[jid]] = (k0 * r0 + e.coef[1]) / k
            out.jnt_stiffness[jid] = k
        elif e.kind == "viscous_damping":
            out.dof_damping[dof] += p["coefficient"]
        elif e.kind == "coulomb_friction":
            out.dof_frictionloss[dof] += p["force"]
        elif e.kind == "parameter":
            set_param(out, e.param, p["value"])
        else:
            a = mujoco.mj_name2id(out, mujoco.mjtObj.mjOBJ_ACTUATOR, e.actuator) if e.actuator else 0
            out.actuator_gear[a, 0] *= p["gain"]
    return out


def natural_variable(kind: str) -> str:
    """What the effect's force is a function of, for plots: 'q', 'qd' or 'u'."""
    return {"spring": "q", "unilateral_spring": "q", "actuator_gain": "u", "deadzone": "u", "actuator_delay": "u",
            "constant_force": "q"}.get(kind, "qd")


# --- effects on an approximate model ---------------------------------------------------------

def effect_forces(model: approx.ApproxModel, effs, x, u, smooth=None):
    """Q (n_joints,) of a list of effects at state x, control u. ``smooth``: per joint, the noise
    std of a measured state, for unilateral springs' expected force (fitting only)."""
    Q = [jnp.zeros((), dtype=x.dtype) for _ in model.joints]
    for e in effs:
        if e.kind in NOT_FORCES:   # a constant, or a delay (pirem.diagnose.problem.delay_forces)
            continue
        j = model.joints.index(e.joint)
        q = x[model.state_names.index(model.position_of(e.joint))]
        qd = x[model.state_names.index(model.velocity_of(e.joint))]
        s = (smooth or {}).get(e.joint) if e.kind == "unilateral_spring" else None
        Q[j] = Q[j] + force(e, q[None], qd[None], jnp.asarray(u)[None], smooth=s)[0]
    return jnp.stack(Q)


def load_effects(path: str, model: approx.ApproxModel) -> list[Effect]:
    """The accepted effects of a report.json, checked against the approximate model."""
    if not os.path.isfile(path):
        raise UserError(f"--approx-effects {path}: no such file; pass a report.json written by pirem.diagnose")
    try:
        with open(path) as f:
            rep = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError):
        raise UserError(f"--approx-effects {path}: not a pirem.diagnose report (not JSON)") from None
    if not isinstance(rep, dict) or not isinstance(rep.get("effects"), list):
        raise UserError(f"--approx-effects {path}: not a pirem.diagnose report (no 'effects' list)")
    if rep.get("approx") not in (None, model.name):
        raise UserError(f"--approx-effects {path}: the report is for approximate model '{rep.get('approx')}', "
                        f"the plant's is '{model.name}'")
    out = []
    for k, e in enumerate(rep["effects"]):
        if not isinstance(e, dict):
            raise UserError(f"--approx-effects {path}: effect {k + 1} is not an object with effect, joint, params")
        joint, p = e.get("joint"), e.get("params", {})
        if not isinstance(joint, str) or joint not in model.joints:
            raise UserError(f"--approx-effects {path}: effect {k + 1} acts on joint '{joint}', which model "
                            f"'{model.name}' does not have ({', '.join(model.joints)})")
        if not isinstance(p, dict):
            raise UserError(f"--approx-effects {path}: effect {k + 1}'s params is not an object")
        for key, v in p.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and not (np.isfinite(v) and abs(v) <= 1e6):
                raise UserError(f"--approx-effects {path}: effect {k + 1} ('{e.get('effect')}') has {key} = {v}; "
                                f"it must be a finite number within +-1e6")
        try:
            out.append(from_params(e.get("effect"), joint, p, e.get("actuator")))
        except (KeyError, ValueError, TypeError) as err:
            raise UserError(f"--approx-effects {path}: effect {k + 1} ('{e.get('effect')}') is malformed: "
                            f"{err}; valid kinds: {', '.join(KINDS)}") from None
    return out


def corrected_model(model: approx.ApproxModel, effs: list[Effect], tag: str) -> approx.ApproxModel:
    """The approximate model with the effects' forces in its equations of motion, named
    MODEL+TAG and keyed by the effects themselves (two corrections with one tag but other
    values are other models to the compiled-code cache)."""
    effs = tuple(effs)
    return approx.with_forces(model, f"{model.name}+{tag}", lambda x, u: effect_forces(model, effs, x, u),
                              key=repr(effs))
