"""The diagnosis problem: an approximate model, its step with extra generalized forces, and the
one-step residuals of recorded transitions (step 1 of the method in :mod:`pirem.diagnose`)."""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pirem import approx
from pirem import plant as plants
from pirem.diagnose.criteria import SUBSTEP_S
from pirem.diagnose.effects import effect_forces
from pirem.errors import UserError

# --- the problem --------------------------------------------------------------------------

@dataclass(frozen=True)
class Problem:
    model: approx.ApproxModel
    params: dict
    source: str          # 'seed parameters' or the plant path

    @property
    def joints(self):
        return self.model.joints

    @property
    def pos_idx(self):
        return [self.model.state_names.index(self.model.position_of(j)) for j in self.joints]

    @property
    def vel_idx(self):
        return [self.model.state_names.index(self.model.velocity_of(j)) for j in self.joints]

    def is_slide(self, joint: str) -> bool:
        return joint in self.model.slide_joints

    def damping(self, joint: str) -> float:
        return float(self.params.get("b", 0.0)) if joint == self.model.actuated else 0.0


def resolve_approx(name: str) -> Problem:
    """``--approx``: a model name (the paper's parameters) or an MJCF plant path (its model)."""
    if name.endswith(".xml") or os.path.sep in name:
        p = plants.load(name)
        if p.derived is not None:
            raise UserError(f"--approx {name}: its approximate model is derived from the file "
                            f"(pirem.approx 'mjcf'); diagnosis fits effects to an analytic model: pass "
                            f"one of {', '.join(approx.names())}")
        return Problem(p.approx, p.approx_params, p.path)
    try:
        model = approx.get(name)
    except KeyError:
        raise UserError(f"--approx {name}: unknown approximate model; known: {', '.join(approx.names())}, "
                        f"or the path of an MJCF plant") from None
    return Problem(model, dict(model.seed_params), "seed parameters")


def n_substeps(dt_max: float) -> int:
    return max(1, int(np.ceil(dt_max / SUBSTEP_S - 1e-9)))



def step_fn(prob: Problem, n_sub: int, effs=(), smooth=None):
    """x_{k+1} = step(x_k, u_k, Q, dt): RK4 of the approximate model with the given
    effects and an extra constant generalized force Q. ``smooth``: per joint, the noise std
    of a measured start state, for unilateral springs' expected force (fitting only)."""
    model, params = prob.model, prob.params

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


def transitions(prob: Problem, recs) -> Transitions:
    x0 = np.concatenate([r.x[:-1] for r in recs])
    x1 = np.concatenate([r.x[1:] for r in recs])
    u = np.concatenate([r.u[:-1] for r in recs])
    dt = np.concatenate([np.diff(r.t) for r in recs])
    step = step_fn(prob, n_substeps(dt.max()))
    nj = len(prob.joints)

    @jax.jit
    def residual_and_sensitivity(x, u, dt):
        def one(x, u, dt):
            zero = jnp.zeros(nj, dtype=x.dtype)
            pred = step(x, u, zero, dt)
            G = jax.jacfwd(lambda Q: step(x, u, Q, dt))(zero)
            return pred, G
        return jax.vmap(one)(x, u, dt)

    pred, G = residual_and_sensitivity(jnp.asarray(x0), jnp.asarray(u), jnp.asarray(dt))
    traj = np.concatenate([np.full(len(r.t) - 1, i) for i, r in enumerate(recs)])
    t = np.concatenate([r.t[:-1] for r in recs])
    pred = np.asarray(pred)
    return Transitions(traj, t, dt, x0, 0.5 * (x0 + x1), u, x1 - pred, np.asarray(G), pred)


def one_step_residual(prob: Problem, tr: Transitions, effs) -> np.ndarray:
    """x_{k+1} - f(x_k, u_k) of the approximate model with the effects (exact RK4, not linearized)."""
    step = step_fn(prob, n_substeps(tr.dt.max()), tuple(effs))
    zero = jnp.zeros(len(prob.joints))
    pred = jax.jit(jax.vmap(lambda x, u, dt: step(x, u, zero, dt)))(
        jnp.asarray(tr.x0), jnp.asarray(tr.u), jnp.asarray(tr.dt))
    return (2.0 * tr.xm - tr.x0) - np.asarray(pred)


def robust_sigma(a: np.ndarray) -> np.ndarray:
    return np.maximum(1.4826 * np.median(np.abs(a - np.median(a, axis=0)), axis=0), 1e-9)
