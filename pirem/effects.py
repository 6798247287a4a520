r"""The physics an approximate model may leave out: the registry of effect kinds.

Each effect adds a generalized force Q(q, q_dot, u) to the equation of motion of one joint
(N m on a hinge, N on a slide; q in rad or m), or changes one of the model's constants.
A force is written as Q = sum_i theta_i * f_i(q, q_dot, u; nl) -- linear in the coefficients
theta for a fixed nonlinear parameter nl (the unilateral spring's position; Coulomb friction's
level F, because stuck phases clip at it; its coefficient is then a scale ~1 and the force is
coef x F) -- so that fitting is linear least squares, with nl searched on a grid. The actuator's effects
act on its command path: on c, what the actuator's own law receives (an analytic model's u, its
force; an MJCF actuator's ctrl, before MuJoCo's transmission, gain, bias and force limit -- a
position servo's target angle), so a servo's late command is a delay, not a damping:

=====================  ==========================================  ===================================
effect                 Q                                           params
=====================  ==========================================  ===================================
spring                 -k (q - q0)                                 stiffness k > 0, rest_position q0
unilateral_spring      -k (q - q_w) beyond q_w ("above": q > q_w;  stiffness k > 0, position q_w, side
                       "below": q < q_w), 0 before it
viscous_damping        -c q_dot                                    coefficient c > 0
coulomb_friction       -F tanh(q_dot / eps), eps = 0.05 (moving);  force F > 0
                       while stuck, whatever holds the joint, up to F
quadratic_drag         -c q_dot |q_dot|                            coefficient c > 0
actuator_gain          c -> g c (delivered = g x commanded)        gain g > 0
constant_force         F                                           force F
deadzone               c -> c - clip(c, -w, w) (a dead band)       width w > 0, fraction ~1
actuator_delay         c -> c delayed by tau                       delay_s tau >= 0
parameter              a model constant changed                    name, value, nominal
=====================  ==========================================  ===================================

Every kind is one :class:`Kind` record in :data:`KINDS`: its force law (``features``), its
parameters with units and bounds, the MJCF change that adds it to a simulator, whether an
MjModel's arrays can hold it, and what it is (an actuator's, a constant, a delay). Every module
asks the record (:func:`kind`); none tests a kind's name. A new kind is one record here.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.scipy.special import ndtr as jax_ndtr
from scipy.special import ndtr as scipy_ndtr

from pirem import approx
from pirem.actuators import Actuator

COULOMB_EPS = 0.05   # rad/s or m/s: the velocity over which Coulomb friction's sign is smoothed


class Effect(NamedTuple):
    """One fitted effect: kind, the joint it acts on, its coefficients and nonlinear parameter."""

    kind: str
    joint: str
    coef: tuple          # the linear coefficients theta
    nl: float | None = None      # unilateral_spring: position q_w
    side: str | None = None      # unilateral_spring: "above" | "below"
    actuator: str | None = None  # an actuator's effect: the actuator ("" for a model's only, unnamed one)
    param: str | None = None     # parameter: the model constant (``m``, ``l``; ``BODY.mass``, ``JOINT.armature``)
    nominal: float | None = None  # parameter: its value in the model; coef = (value - nominal,)


@dataclass(frozen=True)
class Kind:
    """One kind of effect. ``features(q, qd, u, nl, side, xp, smooth)`` -> (n, n_coef);
    ``params(e)`` its physical parameters (SI units) and ``build(kind, joint, p, actuator)`` the
    inverse; ``units(f, q, param)`` their units given the joint's force and position units;
    ``mjcf(e, p, ctx)`` the MJCF change (``ctx``: :class:`MjcfContext`); ``to_mjmodel(mj, e, p)`` the same change in
    an MjModel's arrays (None: a compiled model cannot hold it)."""

    name: str
    features: Callable
    params: Callable
    build: Callable
    units: Callable
    mjcf: Callable
    to_mjmodel: Callable | None = None
    n_coef: int = 1
    lower: tuple = (0.0,)        # the coefficients' physical lower bounds (sign constraints)
    # the nonlinear parameter searched on a grid: "position" (a spring's, with a side),
    # "level" (a friction force, the coefficient its scale), "width" (a dead band), "delay"
    nl: str | None = None
    nl_start: float | None = None    # a candidate's nonlinear parameter before its search
    nl_lower: float = -np.inf        # its physical lower bound in the exact refinement
    sides: tuple = (None,)           # one candidate per side on each joint
    actuator: bool = False           # an effect of one actuator: it sees that actuator's force
    constant: bool = False           # a constant of the model, not a force (one candidate per constant)
    delayed: bool = False            # a function of earlier controls (pirem.diagnose.problem.delay_forces)
    stiction: bool = False           # stuck phases hold the joint up to the force
    smoothed: bool = False           # the feature is the expectation given a noisy position
    in_approx: bool = True           # an approximate model without a control history can hold it
    variable: str = "qd"             # what its force is a function of, for plots: q, qd or u
    uniform: bool = False            # the same force in every state (a constant torque): it follows nothing
    magnitude: tuple = ("", 0.0)     # (parameter, its value for "no effect") for discovery's interval rule
    location: str = ""               # the parameter that places the law on its joint (a spring's rest
    #                                  position), for discovery's placement rule
    floors: tuple = ()               # parameters whose intervals are clipped at 0
    fraction_range: tuple | None = None  # the coefficient's plausible range (a dead band's fraction)

    @property
    def force(self) -> bool:
        """A generalized force of the state and control (not a constant, not a delay)."""
        return not (self.constant or self.delayed)

    def plausible(self, coef) -> bool:
        """Whether a fitted candidate is the physics it names (a band as wide as the commands
        with a fraction f is an actuator gain of 1 - f, not a dead band)."""
        if self.fraction_range is None:
            return True
        lo, hi = self.fraction_range
        return lo <= coef[0] <= hi


def _relu_expected(d, s, xp):
    """E[max(0, d + n)], n ~ N(0, s^2): the one-sided spring's penetration seen through a noisy
    measurement of the position (s = 0: max(0, d)). A traced s (an input of a compiled fit) is
    taken to be positive: its caller leaves out the zeros."""
    if s is None or (not isinstance(s, jax.core.Tracer) and s <= 0):
        return xp.maximum(d, 0.0)
    z = d / s
    cdf = scipy_ndtr(z) if xp is np else jax_ndtr(z)
    return d * cdf + s * xp.exp(-0.5 * z * z) / np.sqrt(2.0 * np.pi)


def smooth_inputs(smooth) -> tuple:
    """``smooth`` (joint -> a noisy start's std) as (joints, values), a compiled step's input;
    joints without noise left out (the hard law, as for 0)."""
    joints = tuple(j for j, v in (smooth or {}).items() if v is not None and v > 0)
    return joints, np.array([smooth[j] for j in joints], dtype=float)


def _unilateral(q, qd, u, nl, side, xp, smooth):
    d = q - nl
    f = -_relu_expected(d, smooth, xp) if side == "above" else _relu_expected(-d, smooth, xp)
    return f[..., None]


def param_unit(name: str) -> str:
    """The unit of a model constant, by its name."""
    if name.endswith(".armature") or name == "I":
        return "kg m^2"
    if name.endswith(".mass") or name in ("m", "m_c", "m_p"):
        return "kg"
    return {"l": "m", "g": "m/s^2"}.get(name, "")


def _act(e: Effect) -> str:
    return f" {e.actuator}" if e.actuator else ""


def _mjcf_parameter(e: Effect, p: dict, _damping) -> str:
    name, _, attr = e.param.partition(".")
    if attr == "mass":
        return f'<body name="{name}"> ... <inertial mass="{p["value"]:.4g}" .../>  (inertia scaled with it)'
    if attr:
        return f'<joint name="{name}" {attr}="{p["value"]:.4g}"/>'
    return (f"the approximate model's constant {name} = {p['value']:.4g} (it read {p['nominal']:.4g} from "
            f"the MJCF or the paper)")


def _mj_spring(mj, e: Effect, p: dict) -> None:
    jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, e.joint)
    k0, r0 = float(mj.jnt_stiffness[jid]), float(mj.qpos_spring[mj.jnt_qposadr[jid]])
    k = k0 + p["stiffness"]
    if k <= 0.0:   # no spring at all (a candidate fitted to zero stiffness): nothing to change
        return
    mj.qpos_spring[mj.jnt_qposadr[jid]] = (k0 * r0 + e.coef[1]) / k
    mj.jnt_stiffness[jid] = k


def _dof(mj, joint: str) -> int:
    return mj.jnt_dofadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, joint)]


def _mj_add(array, i: int, value: float) -> None:
    array[i] += value


def _mjcf_gain(e: Effect, p: dict, act: "Actuator | None") -> str:
    g = p["gain"]
    name = f' name="{e.actuator}"' if e.actuator else ""
    if act is None or act.law == "motor":
        gear = g * (act.gear if act else 1.0)
        return (f'<motor{name} joint="{e.joint}" gear="{gear:.4g}"/>  '
                f'(the motor\'s gear multiplied by {g:.4g}: it delivers {g:.4g} x the commanded force)')
    gain = " ".join(f"{v * g:.4g}" for v in act.gainprm)
    bias = " ".join(f"{v:.4g}" for v in act.biasprm)
    return (f'<general{name} gainprm="{gain}" biasprm="{bias}" .../>  (a {act.law} actuator whose command '
            f'arrives scaled by {g:.4g}: its gain times {g:.4g}, its bias -- the servo\'s feedback on position '
            f'and velocity -- unchanged)')


def _mj_gain(mj, e: Effect, p: dict) -> None:
    """The command path's gain: the actuator's gain (gainprm, the force per unit ctrl) times g;
    its bias (a servo's feedback) is unchanged. For a motor the same as its gear times g."""
    a = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_ACTUATOR, e.actuator) if e.actuator else 0
    mj.actuator_gainprm[a, :3] *= p["gain"]


def _one(kind, joint, p, actuator, key):
    return Effect(kind, joint, (float(p[key]),))


def _force_units(*names):
    return lambda f, q, _: {n: f for n in names}


KINDS: dict[str, Kind] = {k.name: k for k in (
    Kind("spring", n_coef=2, lower=(0.0, -np.inf), variable="q", magnitude=("stiffness", 0.0), location="rest_position",
         features=lambda q, qd, u, nl, side, xp, smooth: xp.stack([-q, xp.ones_like(q)], axis=-1),
         params=lambda e: {"stiffness": float(e.coef[0]),
                           "rest_position": float(e.coef[1] / e.coef[0]) if e.coef[0] else float("nan")},
         build=lambda kind, j, p, a: Effect(kind, j, (float(p["stiffness"]),
                                                      float(p["stiffness"]) * float(p["rest_position"]))),
         units=lambda f, q, _: {"stiffness": f"{f}/{q}", "rest_position": q},
         mjcf=lambda e, p, _: f'<joint name="{e.joint}" stiffness="{p["stiffness"]:.4g}" '
                              f'springref="{p["rest_position"]:.4g}"/>',
         to_mjmodel=_mj_spring),
    Kind("unilateral_spring", nl="position", nl_start=0.0, sides=("above", "below"), smoothed=True, variable="q",
         magnitude=("stiffness", 0.0), location="position", features=_unilateral,
         params=lambda e: {"stiffness": float(e.coef[0]), "position": float(e.nl), "side": e.side},
         build=lambda kind, j, p, a: _unilateral_effect(kind, j, p),
         units=lambda f, q, _: {"stiffness": f"{f}/{q}", "position": q},
         mjcf=lambda e, p, _: _mjcf_stop(e, p)),
    Kind("viscous_damping", magnitude=("coefficient", 0.0),
         features=lambda q, qd, u, nl, side, xp, smooth: (-qd)[..., None],
         params=lambda e: {"coefficient": float(e.coef[0])},
         build=lambda kind, j, p, a: _one(kind, j, p, a, "coefficient"),
         units=lambda f, q, _: {"coefficient": f"{f} s/{q}"},
         mjcf=lambda e, p, ctx: (f'<joint name="{e.joint}" damping="{ctx.damping + p["coefficient"]:.4g}"/>  '
                                 f'(the model\'s {ctx.damping:.4g} plus {p["coefficient"]:.4g})'),
         to_mjmodel=lambda mj, e, p: _mj_add(mj.dof_damping, _dof(mj, e.joint), p["coefficient"])),
    Kind("coulomb_friction", nl="level", nl_start=1.0, stiction=True, magnitude=("force", 0.0), floors=("force",),
         features=lambda q, qd, u, nl, side, xp, smooth: (-nl * xp.tanh(qd / COULOMB_EPS))[..., None],
         params=lambda e: {"force": float(e.coef[0] * e.nl)},
         build=lambda kind, j, p, a: Effect(kind, j, (1.0,), float(p["force"])),
         units=_force_units("force"),
         mjcf=lambda e, p, _: f'<joint name="{e.joint}" frictionloss="{p["force"]:.4g}"/>',
         to_mjmodel=lambda mj, e, p: _mj_add(mj.dof_frictionloss, _dof(mj, e.joint), p["force"])),
    Kind("quadratic_drag", magnitude=("coefficient", 0.0),
         features=lambda q, qd, u, nl, side, xp, smooth: (-qd * xp.abs(qd))[..., None],
         params=lambda e: {"coefficient": float(e.coef[0])},
         build=lambda kind, j, p, a: _one(kind, j, p, a, "coefficient"),
         units=lambda f, q, _: {"coefficient": f"{f} s^2/{q}^2"},
         mjcf=lambda e, p, _: (f"no MJCF attribute: add qfrc_applied[dof of '{e.joint}'] = "
                               f"-{p['coefficient']:.4g} * qvel * |qvel| before each mj_step (or a passive-force "
                               f"plugin)")),
    Kind("actuator_gain", lower=(-1.0,), actuator=True, variable="u", magnitude=("gain", 1.0),
         features=lambda q, qd, u, nl, side, xp, smooth: u[..., None] * xp.ones_like(q)[..., None],
         params=lambda e: {"gain": float(1.0 + e.coef[0])},
         build=lambda kind, j, p, a: Effect(kind, j, (float(p["gain"]) - 1.0,), actuator=a or ""),
         units=lambda f, q, _: {"gain": "1"},
         mjcf=lambda e, p, ctx: _mjcf_gain(e, p, ctx.actuator),
         to_mjmodel=_mj_gain),
    Kind("constant_force", lower=(-np.inf,), variable="q", uniform=True, magnitude=("force", 0.0),
         features=lambda q, qd, u, nl, side, xp, smooth: xp.ones_like(q)[..., None],
         params=lambda e: {"force": float(e.coef[0])},
         build=lambda kind, j, p, a: _one(kind, j, p, a, "force"),
         units=_force_units("force"),
         mjcf=lambda e, p, _: (f"no MJCF attribute: add qfrc_applied[dof of '{e.joint}'] = {p['force']:.4g} "
                               f"(a constant generalized force)")),
    Kind("parameter", lower=(-np.inf,), constant=True, floors=("value",),   # coef >= -nominal: Spec bounds
         features=lambda q, qd, u, nl, side, xp, smooth: xp.zeros(q.shape + (0,)),
         params=lambda e: {"name": e.param, "value": float(e.nominal + e.coef[0]), "nominal": float(e.nominal)},
         build=lambda kind, j, p, a: Effect(kind, j, (float(p["value"]) - float(p["nominal"]),),
                                            param=str(p["name"]), nominal=float(p["nominal"])),
         units=lambda f, q, param: {"value": param_unit(param or ""), "nominal": param_unit(param or "")},
         mjcf=_mjcf_parameter,
         to_mjmodel=lambda mj, e, p: set_param(mj, e.param, p["value"])),
    Kind("deadzone", nl="width", nl_start=1.0, nl_lower=0.0, actuator=True, variable="u", floors=("width",),
         magnitude=("width", 0.0), fraction_range=(0.5, 1.5),
         # the actuator's force u_f gives u_f - clip(u_f, -w, w): Q = -clip(u_f, -w, w)
         features=lambda q, qd, u, nl, side, xp, smooth: (-xp.clip(u, -nl, nl))[..., None] * xp.ones_like(q)[..., None],
         params=lambda e: {"width": float(e.nl), "fraction": float(e.coef[0])},
         build=lambda kind, j, p, a: Effect(kind, j, (float(p.get("fraction", 1.0)),), float(p["width"]),
                                            actuator=a or ""),
         units=lambda f, q, _: {"width": f, "fraction": "1"},
         mjcf=lambda e, p, _: (f"no MJCF attribute: a dead band in the command of the actuator{_act(e)}: its input "
                               f"c becomes sign(c) max(|c| - {p['width']:.4g}, 0) (filter ctrl before each mj_step)")),
    Kind("actuator_delay", n_coef=0, lower=(), nl="delay", nl_start=0.0, nl_lower=0.0, actuator=True, delayed=True,
         floors=("delay_s",),
         in_approx=False, variable="u", magnitude=("delay_s", 0.0),
         # no coefficient: the force is the delayed control's (pirem.diagnose.problem.delay_forces)
         features=lambda q, qd, u, nl, side, xp, smooth: xp.zeros(q.shape + (0,)),
         params=lambda e: {"delay_s": float(e.nl)},
         build=lambda kind, j, p, a: Effect(kind, j, (), float(p["delay_s"]), actuator=a or ""),
         units=lambda f, q, _: {"delay_s": "s"},
         mjcf=lambda e, p, _: (f"no MJCF attribute: the control reaches the actuator{_act(e)} {p['delay_s']:.4g} s "
                               f"late (delay ctrl by that before each mj_step, e.g. mujoco.sysid's apply_delay)")),
)}

PARAMETER = "parameter"   # the kind of a wrong model constant (Problem.constants' candidates)


def _unilateral_effect(kind: str, joint: str, p: dict) -> Effect:
    if p.get("side") not in ("above", "below"):
        raise ValueError("unilateral_spring needs side 'above' or 'below'")
    return Effect(kind, joint, (float(p["stiffness"]),), float(p["position"]), p["side"])


def _mjcf_stop(e: Effect, p: dict) -> str:
    lo, hi = ("-1e6", f'{p["position"]:.4g}') if e.side == "above" else (f'{p["position"]:.4g}', "1e6")
    return (f'<tendon><fixed name="{e.joint}_stop" stiffness="{p["stiffness"]:.4g}" springlength="{lo} {hi}">'
            f'<joint joint="{e.joint}" coef="1"/></fixed></tendon>  (a spring acting only beyond {p["position"]:.4g})')


def kind(name: str) -> Kind:
    """The registry's record of a kind (a KeyError for a name it does not hold)."""
    if name not in KINDS:
        raise KeyError(name)
    return KINDS[name]


# the kinds an MjModel's own arrays can hold (a compiled model takes no new elements)
IN_MJMODEL = tuple(k.name for k in KINDS.values() if k.to_mjmodel is not None)


def n_coef(name: str) -> int:
    """Linear coefficients: a spring's two, none for a delay (its delay is its nonlinear parameter)."""
    return kind(name).n_coef


def lower_bounds(name: str) -> list[float]:
    """Sign constraints of the coefficients (physical effects only)."""
    return list(kind(name).lower)


def features(name: str, q, qd, u, nl=None, side=None, xp=jnp, smooth=None):
    """(n, n_coef) features f_i of Q = sum_i theta_i f_i. ``smooth``: the std of the measurement
    noise on q; a unilateral spring's feature is then its expectation given the measured q,
    which removes the errors-in-variables bias of a barely touched spring (the force is the
    hard law in simulation, smooth = None)."""
    return kind(name).features(q, qd, u, nl, side, xp, smooth)


def force(e: Effect, q, qd, u, xp=jnp, smooth=None):
    """Q of one effect."""
    f = features(e.kind, q, qd, u, e.nl, e.side, xp=xp, smooth=smooth)
    return f @ xp.asarray(e.coef, dtype=f.dtype)


def params(e: Effect) -> dict:
    """The effect's physical parameters, in SI units."""
    return kind(e.kind).params(e)


def from_params(name: str, joint: str, p: dict, actuator: str | None = None) -> Effect:
    """The inverse of :func:`params` (e.g. an effect read back from report.json; ``actuator``:
    its ``actuator`` entry)."""
    return kind(name).build(name, joint, p, actuator)


def units(name: str, slide: bool, param: str | None = None) -> dict:
    """The units of the kind's parameters on a slide (N, m) or a hinge (N m, rad)."""
    f, q = ("N", "m") if slide else ("N m", "rad")
    return kind(name).units(f, q, param)


class MjcfContext(NamedTuple):
    """What an effect's MJCF change reads from the model: the joint's damping, the actuator's law."""

    damping: float = 0.0
    actuator: Actuator | None = None


def mjcf(e: Effect, joint_damping: float = 0.0, actuator: Actuator | None = None) -> str:
    """The same physics as an MJCF change (``actuator``: an MJCF model's actuator the effect
    is on, so that a servo's change names its gain, not a gear)."""
    return kind(e.kind).mjcf(e, params(e), MjcfContext(joint_damping, actuator))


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
    """A copy of the MjModel ``mj`` with the effects in its arrays (the kinds of
    :data:`IN_MJMODEL`): a spring adds to the joint's stiffness (its reference moved so that
    both springs' forces add), damping and dry friction add to the dof's, a gain multiplies the
    actuator's gain (a motor's force per ctrl; a servo's, its feedback unchanged), a constant is set."""
    out = mj.__copy__()
    for e in effs:
        k = kind(e.kind)
        if k.to_mjmodel is None:
            raise ValueError(f"{e.kind} on {e.joint} is not an MjModel attribute")
        k.to_mjmodel(out, e, params(e))
    return out


# --- effects on an approximate model ---------------------------------------------------------

def effect_forces(model: approx.ApproxModel, effs, x, u, smooth=None):
    """Q (n_joints,) of a list of effects at state x, control u. ``smooth``: per joint, the noise
    std of a measured state, for unilateral springs' expected force (fitting only)."""
    Q = [jnp.zeros((), dtype=x.dtype) for _ in model.joints]
    for e in effs:
        k = kind(e.kind)
        if not k.force:   # a constant, or a delay (pirem.diagnose.problem.delay_forces)
            continue
        j = model.joints.index(e.joint)
        q = x[model.state_names.index(model.position_of(e.joint))]
        qd = x[model.state_names.index(model.velocity_of(e.joint))]
        s = (smooth or {}).get(e.joint) if k.smoothed else None
        Q[j] = Q[j] + force(e, q[None], qd[None], jnp.ravel(u)[:1], smooth=s)[0]   # the model's one actuator
    return jnp.stack(Q)


def corrected_model(model: approx.ApproxModel, effs: list[Effect], tag: str) -> approx.ApproxModel:
    """The approximate model with the effects' forces in its equations of motion, named
    MODEL+TAG and keyed by the effects themselves (two corrections with one tag but other
    values are other models to the compiled-code cache)."""
    effs = tuple(effs)
    return approx.with_forces(model, f"{model.name}+{tag}", lambda x, u: effect_forces(model, effs, x, u),
                              key=repr(effs))
