"""One-step predictions of an MJCF approximate model, simulated by MuJoCo, for the diagnosis.

The diagnosis needs, for every recorded transition (x_k, u_k, dt_k), the model's prediction
x_{k+1} = f(x_k, u_k) with the candidate effects' forces acting, and its sensitivity to an
extra constant generalized force Q. For an MJCF model both come from MuJoCo itself: all
transitions are stepped at once with :func:`mujoco.rollout.rollout`, one physics step at a
time (``mjSTATE_CTRL | mjSTATE_QFRC_APPLIED`` as the control), so that the effects' forces are
evaluated from the state at every physics step (at its extrapolated midpoint: second order, as
MuJoCo's own passive forces are under RK4);
the sensitivity is a central difference in Q (:meth:`MujocoSteps.sensitivity`).

The state is x = [q_1, q_1_dot, q_2, q_2_dot, ...] over the model's hinge and slide joints
in file order (:func:`pirem.derived.state_model`); the control u drives the model's first
actuator. A recorded period dt is split into ceil(dt / timestep) equal physics steps.
"""
from __future__ import annotations

import mujoco
import mujoco.rollout
import numpy as np

from pirem import effects as fx
from pirem.diagnose.command import commanded
from pirem.diagnose.criteria import DELAY_HISTORY

_SPEC = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
_CONTROL = int(mujoco.mjtState.mjSTATE_CTRL) | int(mujoco.mjtState.mjSTATE_QFRC_APPLIED)


_POOLS: dict[int, mujoco.rollout.Rollout] = {}


def _pool(nthread: int) -> mujoco.rollout.Rollout:
    """One thread pool per size for the process (mujoco.rollout.rollout starts and joins one per
    call: 1.5 s of a 35 s diagnosis of a six-joint arm)."""
    if nthread not in _POOLS:
        _POOLS[nthread] = mujoco.rollout.Rollout(nthread=nthread)
    return _POOLS[nthread]


def _in_arrays(e) -> bool:
    """A joint effect an MjModel's arrays hold (damping, friction loss, a spring), not a command's."""
    k = fx.kind(e.kind)
    return k.to_mjmodel is not None and not k.actuator and not k.constant


def _step_force(e) -> bool:
    """Whether a joint effect's force is evaluated at every physics step (:func:`batch_forces`)."""
    k = fx.kind(e.kind)
    return bool(k.force and not k.actuator)


def batch_forces(prob, effs, x: np.ndarray, smooth=None) -> np.ndarray:
    """Q (n, n_joints) of the joint effects at states x (n, d), in NumPy. (The command-path
    effects, an actuator's, act on ctrl: :func:`pirem.diagnose.problem.commanded`.)"""
    model = prob.model
    Q = np.zeros((len(x), len(model.joints)))
    for e in effs:
        if not _step_force(e):
            continue
        kind = fx.kind(e.kind)
        j = model.joints.index(e.joint)
        q = x[:, model.state_names.index(model.position_of(e.joint))]
        qd = x[:, model.state_names.index(model.velocity_of(e.joint))]
        s = (smooth or {}).get(e.joint) if kind.smoothed else None
        Q[:, j] += np.asarray(fx.force(e, q, qd, q * 0.0, xp=np, smooth=s))
    return Q


class MujocoSteps:
    """Batched one-step predictions of an MjModel whose state is ``model`` (an
    :class:`pirem.approx.ApproxModel` state description of its hinge and slide joints);
    ``prob``: the :class:`pirem.diagnose.Problem` it belongs to (its actuators)."""

    def __init__(self, mj: mujoco.MjModel, model, prob):
        self.mj, self.model, self.prob = mj, model, prob
        jid = [mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, j) for j in model.joints]
        self.dofs = np.array([mj.jnt_dofadr[i] for i in jid])
        self.pos_idx = [model.state_names.index(model.position_of(j)) for j in model.joints]
        self.vel_idx = [model.state_names.index(model.velocity_of(j)) for j in model.joints]
        self.qpos_adr = np.array([mj.jnt_qposadr[i] for i in jid])
        data = mujoco.MjData(mj)
        self.template = np.empty(mujoco.mj_stateSize(mj, _SPEC))
        mujoco.mj_getState(mj, data, self.template, _SPEC)
        t = int(mujoco.mjtState.mjSTATE_TIME)
        self.qpos0 = mujoco.mj_stateSize(mj, t)
        self.qvel0 = mujoco.mj_stateSize(mj, t | int(mujoco.mjtState.mjSTATE_QPOS))
        self.act0 = mujoco.mj_stateSize(mj, t | int(mujoco.mjtState.mjSTATE_QPOS) | int(mujoco.mjtState.mjSTATE_QVEL))
        self._models: dict[int, mujoco.MjModel] = {}
        self._data = [mujoco.MjData(mj) for _ in range(2)]
        self._variants: dict[tuple, "MujocoSteps"] = {}

    def with_constants(self, values: dict) -> "MujocoSteps":
        """The same model with some of its constants (``BODY.mass``, ``JOINT.armature``) set."""
        key = tuple(sorted((k, float(v)) for k, v in values.items()))
        if key not in self._variants:
            if len(self._variants) > 64:
                self._variants.clear()
            mj = self.mj.__copy__()
            for name, value in key:
                fx.set_param(mj, name, value)
            self._variants[key] = MujocoSteps(mj, self.model, self.prob)
        return self._variants[key]

    def with_effects(self, effs) -> "MujocoSteps":
        """The same model with joint effects in its arrays (:func:`pirem.effects.corrected_mjmodel`):
        a damping MuJoCo integrates implicitly, a friction loss its solver holds, as the plant's."""
        key = ("effects", tuple(effs))
        if key not in self._variants:
            if len(self._variants) > 64:
                self._variants.clear()
            self._variants[key] = MujocoSteps(fx.corrected_mjmodel(self.mj, list(effs)), self.model, self.prob)
        return self._variants[key]

    def _model(self, n_sub: int, dt: float) -> mujoco.MjModel:
        """The model with its timestep set to dt / n_sub (one per distinct period)."""
        key = round(dt / n_sub * 1e12)
        if key not in self._models:
            m = self.mj.__copy__()
            m.opt.timestep = dt / n_sub
            m.actuator_ctrllimited[:] = 0   # ctrl arrives clamped (Problem.actuator_input), then changed
            self._models[key] = m
        return self._models[key]

    def _states(self, x: np.ndarray, act: np.ndarray | None = None) -> np.ndarray:
        s = np.tile(self.template, (len(x), 1))
        s[:, self.qpos0 + self.qpos_adr] = x[:, self.pos_idx]
        s[:, self.qvel0 + self.dofs] = x[:, self.vel_idx]
        if act is not None and self.mj.na:
            s[:, self.act0:self.act0 + self.mj.na] = act
        return s

    def activations(self, x: np.ndarray, u: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(T, na) one recording's actuator activations at its samples, which it does not carry:
        from the first command's steady state (a filter's activation equals its held input),
        MuJoCo's own update over each sample from the measured state under the recorded command
        (a filter's activation does not depend on the state)."""
        if not self.mj.na:
            return np.zeros((len(t), 0))
        ctrl = commanded(self.prob, (), np.asarray(u, float), None, np.r_[np.diff(t), 0.0][:len(t)])
        act = np.zeros((len(t), self.mj.na))
        for a in np.flatnonzero(self.mj.actuator_actadr >= 0):
            act[0, self.mj.actuator_actadr[a]] = ctrl[0, a]
        dt = np.diff(t)
        for k in range(len(t) - 1):
            _, act[k + 1] = self.advance(x[k:k + 1], ctrl[k:k + 1], dt[k:k + 1], act=act[k:k + 1], return_act=True)
        return act

    def _read(self, s: np.ndarray) -> np.ndarray:
        x = np.empty((len(s), len(self.model.state_names)))
        x[:, self.pos_idx] = s[:, self.qpos0 + self.qpos_adr]
        x[:, self.vel_idx] = s[:, self.qvel0 + self.dofs]
        return x

    def step(self, x0, u, dt, effs=(), Q=None, smooth=None, u_hist=None, act=None, return_act=False):
        """x_{k+1} (n, d) from x0 (n, d) under the command u ((n,) or (n, n_actuators)) over dt
        (n,) s: the command-path effects change the ctrl (:func:`commanded`; ``u_hist`` the
        earlier commands, default u held), the joint effects' forces and an extra constant
        generalized force Q (n, n_joints) act as qfrc_applied. ``act``: (n, na) the actuators'
        activations at x0 (a filter's); ``return_act``: also return them at x_{k+1}."""
        x0, u, dt = np.asarray(x0, float), np.asarray(u, float), np.asarray(dt, float)
        constants = [e for e in effs if fx.kind(e.kind).constant]
        if constants:   # a wrong constant: the model with it changed, the other effects as forces
            return self.with_constants({e.param: e.nominal + e.coef[0] for e in constants}).step(
                x0, u, dt, [e for e in effs if not fx.kind(e.kind).constant], Q, smooth, u_hist, act, return_act)
        held = [e for e in effs if _in_arrays(e)]
        if held:        # damping, friction, a spring: in the model's arrays, integrated as MuJoCo does
            return self.with_effects(held).step(x0, u, dt, [e for e in effs if not _in_arrays(e)], Q, smooth, u_hist,
                                                act, return_act)
        if u_hist is None:
            u_hist = np.repeat(u[:, None], DELAY_HISTORY, axis=1)
        if not any(fx.kind(e.kind).delayed for e in effs):
            return self.advance(x0, commanded(self.prob, effs, u, u_hist, dt), dt, effs, Q, smooth, act, return_act)
        # a late command arrives within the sample: the ctrl of every physics step
        n_sub = int(np.max(np.ceil(dt / self.mj.opt.timestep - 1e-6)))
        ctrl = np.stack([commanded(self.prob, effs, u, u_hist, dt, at=(i / n_sub, (i + 1) / n_sub))
                         for i in range(n_sub)], axis=1)
        return self.advance(x0, ctrl, dt, effs, Q, smooth, act, return_act)

    def advance(self, x0, ctrl, dt, effs=(), Q=None, smooth=None, act=None, return_act=False):
        """x_{k+1} from x0 with ctrl (n, n_actuators) as the actuators' input (not clamped again),
        or (n, n_physics_steps, n_actuators) one per physics step of the sample."""
        out = np.empty_like(x0)
        act_out = np.zeros((len(x0), self.mj.na))
        base = self.mj.opt.timestep
        n_sub = np.maximum(1, np.ceil(dt / base - 1e-6)).astype(int)
        # the input and the applied force held over the sample (no effect's force evaluated per
        # physics step): all its physics steps in one call; otherwise one call per physics step
        held = ctrl.ndim == 2 and not any(_step_force(e) for e in effs)
        for key in np.unique(np.stack([n_sub, np.round(dt * 1e9)], axis=1), axis=0):
            rows = np.flatnonzero((n_sub == key[0]) & (np.round(dt * 1e9) == key[1]))
            m = self._model(int(key[0]), float(dt[rows[0]]))
            s = self._states(x0[rows], None if act is None else act[rows])
            h = float(dt[rows[0]]) / int(key[0])
            per_call = int(key[0]) if held else 1
            prev = None
            for i in range(int(key[0]) // per_call):
                x = self._read(s)
                qfrc = np.zeros((len(rows), self.mj.nv))
                forces = batch_forces(self.prob, effs, self._midpoint(x, prev, h), smooth)
                prev = x
                if Q is not None:
                    forces = forces + Q[rows]
                qfrc[:, self.dofs] = forces
                c = ctrl[rows] if ctrl.ndim == 2 else ctrl[rows, min(i * ctrl.shape[1] // int(key[0]),
                                                                     ctrl.shape[1] - 1)]
                control = np.concatenate([c.reshape(len(rows), self.mj.nu), qfrc], axis=1)[:, None, :]
                state, _ = _pool(len(self._data)).rollout(m, self._data, s, control, control_spec=_CONTROL,
                                                          nstep=per_call)
                s = state[:, -1, :]
            out[rows] = self._read(s)
            act_out[rows] = s[:, self.act0:self.act0 + self.mj.na]
        return (out, act_out) if return_act else out

    def input_sensitivity(self, x0, u, dt, h: float = 1e-4, act=None) -> np.ndarray:
        """d x_{k+1} / d c (n, d, n_actuators): the step's sensitivity to each actuator's input c
        (its clamped ctrl), by central differences of h times the ctrl's scale."""
        x0, dt = np.asarray(x0, float), np.asarray(dt, float)
        u = np.asarray(u, float)
        ctrl = commanded(self.prob, (), u, None, dt)
        rng = self.mj.actuator_ctrlrange
        scale = np.where(self.mj.actuator_ctrllimited, np.maximum(0.5 * (rng[:, 1] - rng[:, 0]), 1e-3), 1.0)
        G = np.empty((len(x0), len(self.model.state_names), self.mj.nu))
        for a in range(self.mj.nu):
            d = np.zeros(self.mj.nu)
            d[a] = h * scale[a]
            plus, minus = self.advance(x0, ctrl + d, dt, act=act), self.advance(x0, ctrl - d, dt, act=act)
            G[:, :, a] = (plus - minus) / (2 * d[a])
        return G

    def _midpoint(self, x: np.ndarray, prev: np.ndarray | None, h: float) -> np.ndarray:
        """The state half a physics step on, extrapolated from the last step's change (at the
        first step, positions moved by h/2 times their velocities): MuJoCo holds qfrc_applied
        over a step, so a force taken there rather than at the step's start is second-order
        accurate, as the model's own springs and dampers are under RK4."""
        if prev is not None:
            return x + 0.5 * (x - prev)
        mid = x.copy()
        mid[:, self.pos_idx] += 0.5 * h * x[:, self.vel_idx]
        return mid

    def sensitivity(self, x0, u, dt, h: float = 1e-4, act=None) -> np.ndarray:
        """d x_{k+1} / d Q (n, d, n_joints) by central differences (h in N m or N)."""
        n, nj = len(x0), len(self.model.joints)
        G = np.empty((n, len(self.model.state_names), nj))
        for j in range(nj):
            Q = np.zeros((n, nj))
            Q[:, j] = h
            G[:, :, j] = (self.step(x0, u, dt, Q=Q, act=act) - self.step(x0, u, dt, Q=-Q, act=act)) / (2 * h)
        return G
