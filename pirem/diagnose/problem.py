"""The diagnosis problem: an approximate model, its step with extra generalized forces, and the
one-step residuals of recorded transitions (step 1 of the method in :mod:`pirem.diagnose`)."""
from __future__ import annotations

import os
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from pirem import actuators, approx, derived, effects as fx, plant as plants
from pirem.diagnose import kinematic
from pirem.diagnose.command import commanded, delayed_input, delayed_weights  # noqa: F401 (re-exported)
from pirem.diagnose.criteria import DELAY_HISTORY, SUBSTEP_S
from pirem.effects import Effect, effect_forces, mjmodel_params
from pirem.errors import UserError

# --- the problem --------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Problem:
    """What the diagnosis fits effects to. ``model``: the state description and, for an analytic
    model, its JAX equations (``params`` its constants); ``mj``: for an MJCF approximate model,
    the MjModel that MuJoCo simulates (``model`` then only names its state,
    :func:`pirem.derived.state_model`)."""

    model: approx.ApproxModel
    params: dict
    source: str          # 'seed parameters' or the plant / model path
    mj: mujoco.MjModel | None = None
    still: frozenset = frozenset()   # joints that never move in the training recordings (:func:`still_joints`)

    @classmethod
    def for_plant(cls, plant: plants.Plant) -> "Problem":
        """A plant's approximate model: analytic, or its derived MJCF model (``pirem.approx = mjcf``)."""
        if plant.derived is not None:
            return cls(derived.state_model(plant.derived, plant.path), {}, plant.path, plant.derived)
        return cls(plant.approx, plant.approx_params, plant.path)

    @cached_property
    def actuators(self) -> tuple[str, ...]:
        """The actuators' names in model order ("" for an analytic model's or an MJCF model's only,
        unnamed one); u has one column per actuator."""
        if self.mj is None:
            return ("",)
        return tuple(mujoco.mj_id2name(self.mj, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or "" for a in range(self.mj.nu))

    @property
    def controls(self) -> tuple[str, ...]:
        """The recordings' control columns: ``u`` for one actuator, ``u_ACTUATOR`` for each of several."""
        return ("u",) if len(self.actuators) <= 1 else tuple(f"u_{a}" for a in self.actuators)

    def actuator_index(self, actuator: str | None) -> int:
        """The column of u (and of ctrl) an actuator's effect reads."""
        return self.actuators.index(actuator or "") if actuator or len(self.actuators) > 1 else 0

    def actuator_joint(self, actuator: str) -> str | None:
        """The joint an actuator's effects are reported on: the one it drives (a joint
        transmission), else the hinge or slide joint its unit control moves most (a tendon, a
        site, a slider-crank); None when it moves none of them."""
        if self.mj is None:
            return self.model.actuated or None
        a = self.actuators.index(actuator)
        if int(self.mj.actuator_trntype[a]) in (int(mujoco.mjtTrn.mjTRN_JOINT), int(mujoco.mjtTrn.mjTRN_JOINTINPARENT)):
            name = mujoco.mj_id2name(self.mj, mujoco.mjtObj.mjOBJ_JOINT, int(self.mj.actuator_trnid[a, 0]))
            return name if name in self.joints else None
        moment = actuators.actuator_moments(self.mj)[a]
        dofs = self.steps.dofs
        if not np.any(np.abs(moment[dofs]) > 1e-12):
            return None
        return self.joints[int(np.argmax(np.abs(moment[dofs])))]

    def actuator_input(self, u, actuator: str | None) -> np.ndarray:
        """(n,) what an actuator's own law receives from the command u ((n,) or (n, n_actuators)):
        an analytic model's u is its force; an MJCF actuator's is its ctrl, clamped to its
        ctrlrange. Command-path effects (a gain, a dead band, a delay) act on this value, before
        the actuator's transmission, gain, bias and dynamics (MuJoCo's own, for an MJCF model)."""
        u = np.asarray(u, float)
        a = self.actuator_index(actuator)
        col = u[..., a] if len(self.actuators) > 1 else u
        if self.mj is not None and self.mj.actuator_ctrllimited[a]:
            col = np.clip(col, *self.mj.actuator_ctrlrange[a])
        return col

    def control_unit(self, actuator: str | None) -> str:
        """The unit of an actuator's input: an analytic model's force (N or N m); an MJCF
        actuator's ctrl by its law (:func:`pirem.actuators.control_unit`)."""
        if self.mj is None:
            return "N" if self.is_slide(self.model.actuated) else "N m"
        a = self.actuator_index(actuator)
        joint = self.actuator_joint(self.actuators[a])
        return actuators.control_unit(actuators.actuator_of(self.mj, a), joint is not None and self.is_slide(joint))

    def filtered(self, actuator: str | None) -> bool:
        """Whether an MJCF actuator has an activation state (a dyntype filter)."""
        return self.mj is not None and int(self.mj.actuator_actadr[self.actuator_index(actuator)]) >= 0

    def actuator(self, actuator: str | None) -> actuators.Actuator | None:
        """An MJCF actuator's law (for its MJCF changes); None for an analytic model."""
        return None if self.mj is None else actuators.actuator_of(self.mj, self.actuator_index(actuator))

    @property
    def constants(self) -> dict:
        """The model constants a ``parameter`` effect may find wrong, with their values: an analytic
        model's (but its damping ``b``, the viscous_damping effect, and gravity ``g``), an MJCF
        model's body masses and joint armatures (:func:`pirem.effects.mjmodel_params`)."""
        if self.mj is not None:
            return mjmodel_params(self.mj)
        return {k: float(v) for k, v in self.params.items() if k not in ("b", "g")}

    def param_joint(self, name: str) -> str:
        """The joint a constant acts on: an MJCF element's own joint (a body's first joint up its
        chain), else the joint whose acceleration it changes most over a fixed set of states."""
        if self.mj is not None:
            elem, _, attr = name.partition(".")
            if attr == "armature":
                return elem
            b = mujoco.mj_name2id(self.mj, mujoco.mjtObj.mjOBJ_BODY, elem)
            while b > 0 and not self.mj.body_jntnum[b]:
                b = self.mj.body_parentid[b]
            return mujoco.mj_id2name(self.mj, mujoco.mjtObj.mjOBJ_JOINT, int(self.mj.body_jntadr[b])) \
                if b > 0 else self.joints[0]
        if len(self.joints) == 1:
            return self.joints[0]
        return self._analytic_param_joints[name]

    @cached_property
    def _analytic_param_joints(self) -> dict:
        """Per analytic constant, the joint whose acceleration it changes most over 16 fixed
        states (one trace for all constants)."""
        rng = np.random.default_rng(0)
        xs = jnp.asarray(rng.normal(scale=0.5, size=(16, len(self.model.state_names))))
        nj, names = len(self.joints), list(self.params)

        def acc(d, x):
            p = {k: v + d[i] for i, (k, v) in enumerate(self.params.items())}
            return self.model.forced(p, x, 1.0, jnp.zeros(nj))[jnp.asarray(self.vel_idx)]

        sens = np.abs(np.asarray(jax.vmap(lambda x: jax.jacfwd(acc)(jnp.zeros(len(names)), x))(xs))).mean(axis=0)
        return {k: self.joints[int(np.argmax(sens[:, i]))] for i, k in enumerate(names)}

    @cached_property
    def sensitivity_cache(self) -> dict:
        return {}

    @cached_property
    def steps(self):
        """MuJoCo's batched one-step predictions (an MJCF model only)."""
        from pirem.diagnose.mujoco_steps import MujocoSteps
        return MujocoSteps(self.mj, self.model, self)

    @property
    def joints(self):
        return self.model.joints

    @property
    def still_values(self) -> dict:
        """The state columns a recording may leave out, a joint's together, with the values they
        then hold (:func:`pirem.recordings.load`'s ``optional``): a joint that never moves rests at
        its model position (an MJCF model's qpos0; else 0) with velocity 0."""
        out = {}
        for j in self.joints:
            q0 = 0.0
            if self.mj is not None:
                q0 = float(self.mj.qpos0[self.steps.qpos_adr[self.joints.index(j)]])
            out[(self.model.position_of(j), self.model.velocity_of(j))] = (q0, 0.0)
        return out

    @property
    def moving_idx(self) -> list[int]:
        """The state coordinates of the joints that move (every one but :attr:`still`'s)."""
        return sorted(i for j in self.joints if j not in self.still
                      for i in (self.model.state_names.index(self.model.position_of(j)),
                                self.model.state_names.index(self.model.velocity_of(j))))

    @property
    def pos_idx(self):
        return [self.model.state_names.index(self.model.position_of(j)) for j in self.joints]

    @property
    def vel_idx(self):
        return [self.model.state_names.index(self.model.velocity_of(j)) for j in self.joints]

    def is_slide(self, joint: str) -> bool:
        return joint in self.model.slide_joints

    def damping(self, joint: str) -> float:
        """The joint's viscous damping in the model (for the effect's MJCF suggestion)."""
        if self.mj is not None:
            return float(self.mj.dof_damping[self.mj.jnt_dofadr[mujoco.mj_name2id(
                self.mj, mujoco.mjtObj.mjOBJ_JOINT, joint)]])
        return float(self.params.get("b", 0.0)) if joint == self.model.actuated else 0.0


def mjcf_problem(path: str, mj: mujoco.MjModel | None = None) -> Problem:
    """Any MuJoCo model with hinge and slide joints as the approximate model, simulated as it is
    (no pirem task fields needed); ``mj``: that model already compiled. Bad input raises
    UserError (one line)."""
    try:
        mj = mujoco.MjModel.from_xml_path(path) if mj is None else mj
    except ValueError as err:
        first = str(err).strip().splitlines()
        raise UserError(f"--approx {path}: not a valid MJCF model: {' '.join(first[:2])}") from None
    unnamed = [a for a in range(mj.nu) if not mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_ACTUATOR, a)]
    if mj.nu > 1 and unnamed:
        raise UserError(f"--approx {path}: actuator {unnamed[0]} has no name; with several actuators each "
                        f"names its control column u_NAME: name every actuator, e.g. <motor name=\"shoulder\" .../>")
    actuators.check_representable(mj, path)
    return Problem(derived.state_model(mj, path), {}, path, mj)


def resolve_approx(name: str) -> Problem:
    """``--approx``: a model name (the paper's parameters), a pirem plant (its approximate model:
    analytic, or derived from the file; a task file's analytic model with its constants) or any
    MJCF model (simulated as it is)."""
    if name.endswith(".toml"):
        return Problem.for_plant(plants.load(name))
    if name.endswith(".xml") or os.path.sep in name:
        path = plants.resolve(name)
        return Problem.for_plant(plants.load(path)) if plants.has_task(path) else mjcf_problem(path)
    try:
        model = approx.get(name)
    except KeyError:
        raise UserError(f"--approx {name}: unknown approximate model; known: {', '.join(approx.names())}, "
                        f"or the path of an MJCF plant") from None
    return Problem(model, dict(model.seed_params), "seed parameters")


def still_joints(prob: Problem, recs) -> frozenset:
    """The joints that never move in the recordings: the position's spread within noise (std at
    most 3 times the measurement noise, estimated from its successive differences, or 1e-6) and
    the recorded velocity not explaining the position's steps (their correlation with the
    trapezoidal integral of the velocity below 0.5; a moving joint's is near 1 at any usable
    sample rate, while coarse samples of a swinging joint can make its successive differences
    as large as its spread)."""
    out = set()
    for j, i, v in zip(prob.joints, prob.pos_idx, prob.vel_idx):
        q = np.concatenate([r.x[:, i] - r.x[:, i].mean() for r in recs])
        dq = np.concatenate([np.diff(r.x[:, i]) for r in recs])
        noise = float(robust_sigma(dq[:, None])[0]) / np.sqrt(2.0)
        if q.std() > max(1e-6, 3.0 * noise):
            continue
        step = np.concatenate([0.5 * (r.x[1:, v] + r.x[:-1, v]) * np.diff(r.t) for r in recs])
        if dq.std() > 1e-12 and step.std() > 1e-12 and np.corrcoef(dq, step)[0, 1] >= 0.5:
            continue
        out.add(j)
    return frozenset(out)


def n_substeps(dt_max: float) -> int:
    return max(1, int(np.ceil(dt_max / SUBSTEP_S - 1e-9)))



def step_fn(prob: Problem, n_sub: int, effs=(), smooth=None):
    """x_{k+1} = step(x_k, u_k, Q, dt): RK4 of the approximate model with the given
    effects and an extra constant generalized force Q. ``smooth``: per joint, the noise std
    of a measured start state, for unilateral springs' expected force (fitting only)."""
    model, params = prob.model, with_constants(prob.params, effs)

    def step(x, u, Q, dt):
        dyn = lambda p, x_, u_: model.forced(p, x_, u_, Q + effect_forces(model, effs, x_, u_, smooth))  # noqa: E731
        return approx.rk4_step(dyn, params, x, u, dt, n_sub)

    return step


class Transitions(NamedTuple):
    traj: np.ndarray   # (n,) index of the recording
    t: np.ndarray      # (n,) s, start of the transition
    dt: np.ndarray     # (n,)
    x0: np.ndarray     # (n, d) measured x_k
    xm: np.ndarray     # (n, d) (x_k + x_{k+1}) / 2
    u: np.ndarray      # (n,)
    r: np.ndarray      # (n, d) residual x_{k+1} - f^a(x_k, u_k)
    G: np.ndarray      # (n, d, n_joints) d f^a / d Q
    pred: np.ndarray   # (n, d) f^a(x_k, u_k)
    Gu: np.ndarray     # (n, d, n_actuators) d f^a / d c: the step's sensitivity to each actuator's
    #                    input (an analytic model's u is its actuated joint's force: G's column)
    u_hist: np.ndarray | None = None   # (n, DELAY_HISTORY[, n_act]) u_{k-1}, u_{k-2}, ... (the
    #                                    recording's u_0 before its start): for a control delay
    act: np.ndarray | None = None      # (n, na) an MJCF model's actuator activations at x_k (a
    #                                    filter's, reconstructed from the commands: MujocoSteps.activations)
    x0_smooth: np.ndarray | None = None  # (n, d) x_k with its positions smoothed by the recorded
    #                                      velocities (:mod:`pirem.diagnose.kinematic`)
    pos_sd: np.ndarray | None = None     # (n, n_joints) those positions' std


def control_history(u: np.ndarray, n: int = DELAY_HISTORY) -> np.ndarray:
    """(len(u), n, ...) u_{k-1}, ..., u_{k-n} of one recording's controls u (T, ...), the first
    control held before the recording began."""
    pad = np.concatenate([np.repeat(u[:1], n, axis=0), u])
    return np.stack([pad[n - i:n - i + len(u)] for i in range(1, n + 1)], axis=1)


def delay_forces(prob: Problem, effs, u, u_hist, dt, xp=np):
    """Q (n, n_joints) of an analytic model's ``actuator_delay`` effects: its u is the force on
    the actuated joint, so the delay's extra force is :func:`delayed_input`. (An MJCF model's
    delay acts on ctrl itself, :func:`commanded`.)"""
    Q = [xp.zeros(len(dt)) for _ in prob.joints]
    for e in effs:
        if fx.kind(e.kind).delayed:
            j = prob.joints.index(e.joint)
            Q[j] = Q[j] + delayed_input(prob, e, u, u_hist, dt, xp=xp)
    return xp.stack(Q, axis=1)


def effect_vector(effs) -> np.ndarray:
    """The effects' coefficients, then each one's shape parameter (``nl``): a compiled
    prediction's input (:func:`with_effect_vector`), one program for every fit of the effects."""
    return np.array([c for e in effs for c in e.coef] + [e.nl for e in effs if e.nl is not None], dtype=float)


def with_effect_vector(effs, vec) -> list:
    """The effects with the values of :func:`effect_vector`'s layout (traceable)."""
    out, i = [], 0
    for e in effs:
        k = fx.n_coef(e.kind)
        out.append(e._replace(coef=tuple(vec[i + m] for m in range(k))))
        i += k
    for n, e in enumerate(out):
        if e.nl is not None:
            out[n] = e._replace(nl=vec[i])
            i += 1
    return out


def with_constants(params: dict, effs) -> dict:
    """An analytic model's constants with the ``parameter`` effects' changes (traceable)."""
    out = dict(params)
    for e in effs:
        if fx.kind(e.kind).constant:
            out[e.param] = out[e.param] + e.coef[0]
    return out


def param_sensitivity(prob: Problem, tr: "Transitions", name: str) -> np.ndarray:
    """d x_{k+1} / d constant (n, d) at every transition: autodiff through the analytic model,
    central differences through MuJoCo (a relative step of 1e-4). Cached per transitions."""
    key = (id(tr.x0), name)
    if key in prob.sensitivity_cache:
        return prob.sensitivity_cache[key]
    if prob.mj is not None:
        h = 1e-4 * max(abs(prob.constants[name]), 1e-2)
        plus, minus = (prob.steps.with_constants({name: prob.constants[name] + s * h}) for s in (1, -1))
        prob.sensitivity_cache[key] = (plus.step(tr.x0, tr.u, tr.dt, act=tr.act)
                                       - minus.step(tr.x0, tr.u, tr.dt, act=tr.act)) / (2 * h)
    else:   # every constant's at once: one trace
        names = list(prob.constants) + ([] if name in prob.constants else [name])
        n_sub = n_substeps(float(tr.dt.max()))
        zero = jnp.zeros(len(prob.joints))

        def after(d, x, u, dt):   # the step with each constant changed by d[i] (parameter effects)
            changed = tuple(Effect(fx.PARAMETER, prob.joints[0], (d[i],), param=k, nominal=prob.params[k])
                            for i, k in enumerate(names))
            return step_fn(prob, n_sub, changed)(x, u, zero, dt)

        S = np.asarray(jax.jit(jax.vmap(jax.jacfwd(after), in_axes=(None, 0, 0, 0)))(
            np.zeros(len(names)), tr.x0, tr.u, tr.dt))   # (n, d, k)
        for i, k in enumerate(names):
            prob.sensitivity_cache[(id(tr.x0), k)] = S[:, :, i]
    return prob.sensitivity_cache[key]


def predict(prob: Problem, x0, u, dt, effs=(), smooth=None, u_hist=None, act=None) -> np.ndarray:
    """x_{k+1} (n, d) of the model with the effects from x0 (n, d) under u (n,) over dt (n,):
    RK4 of the analytic model, or MuJoCo for an MJCF one. ``u_hist``: the earlier controls
    (:class:`Transitions`), for a delay (default: u held); ``act``: an MJCF model's actuator
    activations at x0."""
    if u_hist is None:
        u = np.asarray(u)
        u_hist = np.repeat(u[:, None], DELAY_HISTORY, axis=1)
    if prob.mj is not None:
        return prob.steps.step(x0, u, dt, tuple(effs), smooth=smooth, u_hist=u_hist, act=act)
    Q = delay_forces(prob, effs, u, u_hist, np.asarray(dt, float))
    effs, n_sub = tuple(effs), n_substeps(float(np.max(dt)))
    joints, sd = fx.smooth_inputs(smooth)

    def one(x, u_, Q_, dt_, vec, sd_):   # the fitted values and noise levels as inputs, not constants
        return step_fn(prob, n_sub, with_effect_vector(effs, vec), dict(zip(joints, sd_)))(x, u_, Q_, dt_)
    return np.asarray(jax.jit(jax.vmap(one, in_axes=(0, 0, 0, 0, None, None)))(
        *(np.asarray(a, dtype=np.float64) for a in (x0, u, Q, dt)), effect_vector(effs), sd))


def predict_and_sensitivity(prob: Problem, x0, u, dt, act=None):
    """(x_{k+1} (n, d), d x_{k+1} / d Q (n, d, n_joints), d x_{k+1} / d c (n, d, n_actuators)) of
    the model alone: autodiff through the analytic model, central differences through MuJoCo."""
    if prob.mj is not None:
        st = prob.steps
        return st.step(x0, u, dt, act=act), st.sensitivity(x0, u, dt, act=act), st.input_sensitivity(x0, u, dt, act=act)
    step = step_fn(prob, n_substeps(float(np.max(dt))))
    nj = len(prob.joints)

    @jax.jit
    def residual_and_sensitivity(x, u, dt):
        def one(x, u, dt):
            zero = jnp.zeros(nj, dtype=x.dtype)
            pred = step(x, u, zero, dt)
            G = jax.jacfwd(lambda Q: step(x, u, Q, dt))(zero)
            return pred, G
        return jax.vmap(one)(x, u, dt)

    pred, G = residual_and_sensitivity(*(np.asarray(a, dtype=np.float64) for a in (x0, u, dt)))
    G = np.asarray(G)
    j = prob.joints.index(prob.model.actuated) if prob.model.actuated in prob.joints else 0
    return np.asarray(pred), G, G[:, :, j:j + 1]


def transitions(prob: Problem, recs) -> Transitions:
    x0 = np.concatenate([r.x[:-1] for r in recs])
    x1 = np.concatenate([r.x[1:] for r in recs])
    u = np.concatenate([r.u[:-1] for r in recs])
    dt = np.concatenate([np.diff(r.t) for r in recs])
    act = None
    if prob.mj is not None and prob.mj.na:   # a filter's activation, which the recordings do not carry
        act = np.concatenate([prob.steps.activations(r.x, r.u, r.t)[:-1] for r in recs])
    pred, G, Gu = predict_and_sensitivity(prob, x0, u, dt, act)
    traj = np.concatenate([np.full(len(r.t) - 1, i) for i, r in enumerate(recs)])
    t = np.concatenate([r.t[:-1] for r in recs])
    u_hist = np.concatenate([control_history(r.u)[:-1] for r in recs])
    x0s, sd = smoothed_starts(prob, recs)
    return Transitions(traj, t, dt, x0, 0.5 * (x0 + x1), u, x1 - pred, G, pred, Gu, u_hist, act, x0s, sd)


def smoothed_starts(prob: Problem, recs) -> tuple[np.ndarray, np.ndarray]:
    """(x_k with each joint's position smoothed by its velocity (n, d), those positions' std
    (n, n_joints)) over the transitions of ``recs``: :func:`pirem.diagnose.kinematic.smooth_joint`."""
    x0 = np.concatenate([r.x[:-1] for r in recs]).copy()
    sd = np.zeros((len(x0), len(prob.joints)))
    for j, (i, v) in enumerate(zip(prob.pos_idx, prob.vel_idx)):
        sm = kinematic.smooth_joint([r.t for r in recs], [r.x[:, i] for r in recs], [r.x[:, v] for r in recs])
        x0[:, i] = np.concatenate([s.q[:-1] for s in sm])
        sd[:, j] = np.concatenate([np.full(len(s.q) - 1, s.sigma_smooth) for s in sm])
    return x0, sd


def one_step_residual(prob: Problem, tr: Transitions, effs) -> np.ndarray:
    """x_{k+1} - f(x_k, u_k) of the approximate model with the effects (exact, not linearized)."""
    return (2.0 * tr.xm - tr.x0) - predict(prob, tr.x0, tr.u, tr.dt, effs, u_hist=tr.u_hist, act=tr.act)


def robust_sigma(a: np.ndarray) -> np.ndarray:
    return np.maximum(1.4826 * np.median(np.abs(a - np.median(a, axis=0)), axis=0), 1e-9)
