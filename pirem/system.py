r"""The approximate model f^a behind one interface, with two implementations.

Algorithm 1 needs f^a for a handful of things, and every caller (training, rendering,
recording, diagnosis) asks for them the same way, whichever kind of model it has:

=============================================  =============================================
``step(x, u)``                                  x_{t+1} = f^a(x_t, u_t) over one control period, u (n_u,)
``rollout(params, x0, horizon, u_max)``         states (N+1, d) and controls (N, n_u) under pi
``nominal(params, x0, horizon, u_max)``         pi^a's (x^a_t, u^a_t) from x0 (line 2; no noise;
                                                a run that diverges is a UserError)
``open_loop(x0, us)``                           states (N+1, d) under a control sequence (N, n_u)
``with_forces(name, forces)``                   f^a plus extra generalized forces Q(x, u)
``force_sensitivity(x, u)``                     d x_{t+1} / d Q, (d, n_joints)
``differentiable``                              whether gradients flow through ``step`` (JAX)
=============================================  =============================================

An :class:`Analytic` model's ``closed_loop`` is the traceable form of ``rollout``, for the
losses that differentiate through it.

:class:`Analytic` is an ODE of :mod:`pirem.approx` in JAX (RK4 substeps, zero-order hold on
u): differentiable, so pi^a is found by gradient descent through it, and its sensitivities
come from autodiff. :class:`Simulated` is an MJCF model simulated by MuJoCo (a plant's
derived model, ``pirem.approx = mjcf``): not differentiable, so pi^a is found on it by PILCO
in simulation, and its sensitivities are central finite differences through MuJoCo.
:func:`for_plant` is the one place that chooses between them.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from pirem import approx, plant as plants, policy
from pirem.approx import rigid
from pirem.arrays import device
from pirem.errors import UserError
from pirem.predict import Nominal
from pirem.types import PolicyParams


@dataclass(frozen=True)
class Analytic:
    """An analytic approximate model, discretised: f^a(x, u) over one control period of
    ``ctrl_dt`` s, ``n_sub`` RK4 substeps. Hashable, so it is a static argument of jit."""

    model: approx.ApproxModel
    params: dict
    ctrl_dt: float
    n_sub: int
    differentiable = True

    @property
    def name(self) -> str:
        return self.model.name

    def step(self, x, u):
        return approx.rk4_step(self.model.dynamics, self.params, x, u, self.ctrl_dt, self.n_sub)

    def closed_loop(self, params: PolicyParams, x0, horizon: int, u_max, noise=None):
        """Rollout of pi: xs (N+1, d), us (N, n_u). Traceable (inside jit and grad). ``noise`` (N, d):
        what the policy sees is x_t + noise_t (measurement noise); None: the state itself."""
        return self.closed_loop_posterior(policy.as_posterior(params), x0, horizon, u_max, noise)

    def closed_loop_posterior(self, pi, x0, horizon: int, u_max, noise=None, theta=None):
        """:meth:`closed_loop` for a policy already in its posterior form
        (``policy.as_posterior(params)``): no linear algebra inside, so it vmaps freely.
        ``theta``: one draw of :meth:`draw_coefs` for the whole rollout (None: the model's own
        coefficients; only a model with uncertain coefficients takes one)."""

        def one(x, w):
            u = policy.action(pi, x if w is None else x + w, u_max)
            x_next = self.step(x, u) if theta is None else self.step(x, u, theta)
            return x_next, (x_next, u)

        _, (xs, us) = jax.lax.scan(one, x0, noise, length=horizon)
        return jnp.concatenate([x0[None], xs]), us

    def rollout(self, params: PolicyParams, x0, horizon: int, u_max):
        """:meth:`closed_loop`, compiled: xs (N+1, d), us (N, n_u)."""
        nominal = self.nominal(params, x0, horizon, u_max)
        return nominal.xa, nominal.ua

    def nominal(self, params: PolicyParams, x0, horizon: int, u_max) -> Nominal:
        return jax.block_until_ready(_nominal(self, params, device(x0), horizon, device(u_max)))

    def open_loop(self, x0, us):
        return approx.open_loop(self.model, self.params, device(x0), device(us), self.ctrl_dt, self.n_sub)

    def linearized(self, nominal: Nominal) -> Nominal:
        """``nominal`` with the model's linearisation along it: lin_t = [A_t - I, B_t], A_t and B_t
        the Jacobians of :meth:`step` in x and u at (x^a_t, u^a_t), by forward-mode autodiff."""
        return nominal._replace(lin=_linearization(self, nominal.xa[:-1], nominal.ua))

    def draw_coefs(self, key, n: int):
        """n draws of uncertain coefficients for :meth:`closed_loop_posterior`: None, this model's
        are known (:class:`pirem.uncertain.Uncertain` draws its effects' from their intervals)."""
        return None

    def with_forces(self, name: str, forces: Callable) -> "Analytic":
        """``forces(x, u) -> Q`` (n_joints,), in JAX; ``name`` unique per force law."""
        return Analytic(approx.with_forces(self.model, name, forces), self.params, self.ctrl_dt, self.n_sub)

    def force_sensitivity(self, x, u) -> np.ndarray:
        """d x_{t+1} / d Q for a constant extra generalized force Q over the period, by autodiff."""
        return np.asarray(_force_jacobian(self, device(x, np.float64), device(u, np.float64)))

    def _key(self):
        # the force key too: one corrected model's name with other effect values is another model
        return (self.model.name, self.model.force_key, tuple(sorted(self.params.items())), self.ctrl_dt, self.n_sub)

    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return isinstance(other, Analytic) and self._key() == other._key()


@partial(jax.jit, static_argnames=("sim", "horizon"))
def _nominal(sim: Analytic, params, x0, horizon, u_max) -> Nominal:
    xs, us = sim.closed_loop(params, x0, horizon, u_max)
    return Nominal(xs, us)


@partial(jax.jit, static_argnums=0)
def _linearization(sim: "Analytic", xa, ua):
    d = xa.shape[-1]

    def one(x, u):
        a, b = jax.jacfwd(sim.step, argnums=(0, 1))(x, u)
        return jnp.concatenate([a - jnp.eye(d), b], axis=1)
    return jax.vmap(one)(xa, ua)


@partial(jax.jit, static_argnames=("sim",))
def _force_jacobian(sim: Analytic, x, u):
    m = sim.model
    if m.forced is None:
        raise ValueError(f"approximate model '{m.name}' takes no generalized forces")

    def after(Q):
        dyn = lambda p, x_, u_: m.forced(p, x_, u_, Q)  # noqa: E731
        return approx.rk4_step(dyn, sim.params, x, u, sim.ctrl_dt, sim.n_sub)

    return jax.jacfwd(after)(jnp.zeros(len(m.joints), dtype=x.dtype))


@dataclass(frozen=True, eq=False)
class Simulated:
    """An approximate model that is an MJCF model simulated by MuJoCo: ``mj`` has the plant's
    joints, and the plant's state map, control period and substeps (``plant``). ``marks``:
    what it leaves out of the plant, for messages. ``forces(x, u) -> Q`` (n_joints,), NumPy:
    extra generalized forces, on the joints of the plant's state in their order."""

    plant: plants.Plant
    mj: mujoco.MjModel
    marks: str = ""
    forces: Callable | None = None
    differentiable = False

    @property
    def name(self) -> str:
        return f"{self.plant.name} without {self.marks}" if self.marks else self.plant.name

    @property
    def joints(self) -> tuple[str, ...]:
        return self.plant.approx.joints

    def _dofs(self) -> np.ndarray:
        return np.array([self.mj.jnt_dofadr[mujoco.mj_name2id(self.mj, mujoco.mjtObj.mjOBJ_JOINT, j)]
                         for j in self.joints])

    def _applied(self, extra=None):
        """qfrc_applied(data) for :func:`pirem.plant.advance`: the model's forces plus ``extra``."""
        if self.forces is None and extra is None:
            return None
        dofs, plant = self._dofs(), self.plant

        def applied(data):
            q = np.zeros(self.mj.nv)
            if self.forces is not None:
                q[dofs] += np.asarray(self.forces(plant.state(data), np.array(data.ctrl)))
            if extra is not None:
                q[dofs] += extra
            return q

        return applied

    def _run(self, act, x0, horizon):
        return plants.rollout(self.plant, act, np.random.default_rng(0), x0=np.asarray(x0, np.float64),
                              noise=False, model=self.mj, applied=self._applied(), horizon=horizon)

    def _step(self, x, u, applied):
        """One control period from state x under u, with qfrc_applied(data) ``applied``."""
        data = mujoco.MjData(self.mj)
        self.plant.set_state(data, np.asarray(x, np.float64))
        mujoco.mj_forward(self.mj, data)
        plants.advance(self.mj, data, np.asarray(u, np.float64), self.plant.n_substeps, applied)
        return self.plant.state(data)

    def step(self, x, u):
        return self._step(x, u, self._applied())

    def rollout(self, params: PolicyParams, x0, horizon: int, u_max):
        """xs (n+1, d), us (n, n_u): n = horizon, or fewer where the simulation diverged."""
        traj = self._run(policy.controller(params, u_max), x0, horizon)
        return traj.x_true, traj.u

    def nominal(self, params: PolicyParams, x0, horizon: int, u_max) -> Nominal:
        traj = self._run(policy.controller(params, u_max), x0, horizon)
        if traj.status != "ok":
            raise UserError(f"{self.plant.path}: pi^a's run on the derived model {traj.status}; check the "
                            f"MJCF's timestep and what pirem.unmodeled leaves out")
        return Nominal(device(traj.x_true), device(traj.u))

    def open_loop(self, x0, us):
        us = np.asarray(us, np.float64).reshape(len(us), -1)
        it = iter(us)
        return self._run(lambda x: next(it, np.zeros(us.shape[1])), x0, len(us)).x_true

    def with_forces(self, name: str, forces: Callable) -> "Simulated":
        """``forces(x, u) -> Q`` (n_joints,) in NumPy, added to any forces the model has."""
        old = self.forces
        both = forces if old is None else (lambda x, u: np.asarray(old(x, u)) + np.asarray(forces(x, u)))
        return Simulated(self.plant, self.mj, f"{self.marks} + {name}".strip(" +"), both)

    def force_sensitivity(self, x, u, h: float = 1e-4) -> np.ndarray:
        """d x_{t+1} / d Q by central differences through MuJoCo (step h in N m or N)."""
        cols = []
        for e in h * np.eye(len(self.joints)):
            plus, minus = (self._step(x, u, self._applied(sign * e)) for sign in (1.0, -1.0))
            cols.append((plus - minus) / (2 * h))
        return np.stack(cols, axis=1)


def for_plant(plant: plants.Plant, max_substep_s: float, derived: str = "jax"):
    """The plant's approximate model: :class:`Analytic` with RK4 substeps of at most
    ``max_substep_s``; for a derived one (``mjcf``), its differentiable copy
    (:mod:`pirem.approx.rigid`) when ``derived`` is 'jax' and the file's dynamics allow it, else
    :class:`Simulated` (MuJoCo itself)."""
    if plant.derived is not None:
        if derived == "jax":
            try:
                model = rigid.copy(plant.derived, plant.approx)
            except ValueError:   # what the copy cannot hold (rigid.unsupported): MuJoCo itself
                return Simulated(plant, plant.derived, plant.derived_marks)
            return Analytic(model, {}, plant.task.ctrl_dt,
                            rigid.substeps(model, plant.task.start, plant.task.ctrl_dt, max_substep_s))
        return Simulated(plant, plant.derived, plant.derived_marks)
    n_sub = max(1, int(np.ceil(plant.task.ctrl_dt / max_substep_s - 1e-9)))
    return Analytic(plant.approx, plant.approx_params, plant.task.ctrl_dt, n_sub)
