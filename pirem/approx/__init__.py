"""Analytic approximate models f^a of eq. (4), written in JAX.

Each model is a continuous-time ODE ``xdot = dynamics(params, x, u)`` whose
parameters are read from the plant's MJCF by element name (never retyped),
discretised with a zero-order hold on u and RK4 substeps. Adding a model means
adding a module here and one line to ``MODELS``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp


@dataclass(frozen=True)
class ApproxModel:
    """An analytic approximate model.

    name: registry name; state_names: names of x's coordinates, in order;
    coords: for each coordinate of x, the MuJoCo joint it is read from and
    whether it is that joint's position ("pos") or velocity ("vel");
    read_params: MjModel -> dict of floats; dynamics: (params, x, u) -> xdot.
    forced: (params, x, u, Q) -> xdot with extra generalized forces Q, one per
    joint in ``joints`` order (N m on a hinge, N on a slide), entering the
    equations of motion where the joint's own forces do; ``dynamics`` is
    ``forced`` with Q = 0. actuated: the joint u drives. seed_params: the
    paper's constants, for recordings that come without an MJCF.
    """

    name: str
    state_names: tuple[str, ...]
    coords: tuple[tuple[str, str], ...]
    read_params: Callable
    dynamics: Callable
    forced: Callable | None = None
    actuated: str = ""
    seed_params: dict | None = None
    slide_joints: tuple[str, ...] = ()
    force_key: str = ""      # what with_forces added, exactly (compiled code is cached by name and this)

    def position_of(self, joint: str) -> str:
        """The state coordinate that is ``joint``'s position (e.g. 'theta')."""
        return self.state_names[self.coords.index((joint, "pos"))]

    def velocity_of(self, joint: str) -> str:
        return self.state_names[self.coords.index((joint, "vel"))]

    @property
    def joints(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(j for j, _ in self.coords))

    @property
    def is_velocity(self) -> tuple[bool, ...]:
        return tuple(kind == "vel" for _, kind in self.coords)


def rk4_step(dynamics, params, x, u, dt: float, n_sub: int):
    """Integrate xdot = dynamics(params, x, u) over dt with n_sub RK4 steps, u held."""
    h = dt / n_sub

    def sub(x, _):
        k1 = dynamics(params, x, u)
        k2 = dynamics(params, x + 0.5 * h * k1, u)
        k3 = dynamics(params, x + 0.5 * h * k2, u)
        k4 = dynamics(params, x + h * k3, u)
        return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4), None

    x, _ = jax.lax.scan(sub, x, None, length=n_sub)
    return x


def open_loop(model: ApproxModel, params, x0, us, dt: float, n_sub: int):
    """States (N+1, d) under a control sequence us (N, n_u) (or (N,) for one actuator)."""

    def step(x, u):
        x_next = rk4_step(model.dynamics, params, x, u, dt, n_sub)
        return x_next, x_next

    _, xs = jax.lax.scan(step, x0, jnp.asarray(us))
    return jnp.concatenate([x0[None], xs])


def with_forces(model: ApproxModel, name: str, forces: Callable, key: str | None = None) -> ApproxModel:
    """``model`` with extra generalized forces ``forces(x, u) -> Q`` (one per joint) in its
    equations of motion: e.g. the effects that pirem.diagnose found. Compiled code is cached by
    the model's name and ``force_key``: ``key`` must identify the force law exactly, its
    parameters included (default: ``name``, which then must)."""
    if model.forced is None:
        raise ValueError(f"approximate model '{model.name}' takes no generalized forces")

    def forced(p, x, u, Q):
        return model.forced(p, x, u, Q + forces(x, u))

    def dynamics(p, x, u):
        return forced(p, x, u, jnp.zeros(len(model.joints), dtype=jnp.result_type(x)))

    return ApproxModel(name, model.state_names, model.coords, model.read_params, dynamics, forced,
                       model.actuated, model.seed_params, model.slide_joints,
                       f"{model.force_key}+{name if key is None else key}")


def get(name: str) -> ApproxModel:
    models = _models()
    if name not in models:
        raise KeyError(name)
    return models[name]


def _models() -> dict:
    from pirem.approx import cartpole, pendulum

    return {"pendulum": pendulum.MODEL, "cartpole": cartpole.MODEL}


def names() -> list[str]:
    return list(_models())
