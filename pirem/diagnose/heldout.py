"""Held-out scoring: open-loop multi-step prediction error on the test recordings for the
approximate, the corrected and the residual-GP model (step 5 of :mod:`pirem.diagnose`)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pirem import gp, learn
from pirem.diagnose.criteria import HORIZON_S
from pirem.diagnose.problem import Problem, Transitions, n_substeps, step_fn

# --- held-out prediction ---------------------------------------------------------------------

def segments(recs, horizon_s: float):
    """Start indices and length H of open-loop segments in each recording."""
    out = []
    for i, r in enumerate(recs):
        dt = np.median(np.diff(r.t))
        H = max(2, int(round(horizon_s / dt)))
        H = min(H, len(r.t) - 1)
        for s in range(0, len(r.t) - H, max(1, H // 2)):
            out.append((i, s, H))
    return out


def multistep_error(prob: Problem, recs, step_model, horizon_s=HORIZON_S) -> float:
    """Normalized multi-step RMSE of ``step_model(x, u, dt) -> x_next`` on segments of the recordings."""
    segs = segments(recs, horizon_s)
    H = min(h for _, _, h in segs)
    x0 = np.stack([recs[i].x[s] for i, s, _ in segs])
    us = np.stack([recs[i].u[s:s + H] for i, s, _ in segs])
    dts = np.stack([np.diff(recs[i].t[s:s + H + 1]) for i, s, _ in segs])
    meas = np.stack([recs[i].x[s + 1:s + H + 1] for i, s, _ in segs])
    std = np.maximum(np.concatenate([r.x for r in recs]).std(axis=0), 1e-9)

    @jax.jit
    def roll(x0, us, dts):
        def one(x0, us, dts):
            def body(x, ud):
                xn = step_model(x, ud[0], ud[1])
                return xn, xn
            _, xs = jax.lax.scan(body, x0, jnp.stack([us, dts], axis=1))
            return xs
        return jax.vmap(one)(x0, us, dts)

    pred = np.asarray(roll(jnp.asarray(x0), jnp.asarray(us), jnp.asarray(dts)))
    err = (pred - meas) / std
    err = np.where(np.isfinite(err), err, 1e3)
    return float(np.sqrt(np.mean(np.minimum(err ** 2, 1e6))))


def residual_gp(tr: Transitions, max_points=128, steps=50):
    """A residual GP on (x_k, u_k) -> r_k, as PI-REM would learn it (no physics), on 128 evenly
    spaced transitions (PI-REM's own default cap, gp_max_points)."""
    X = np.concatenate([tr.x0, tr.u[:, None]], axis=1)
    idx = np.unique(np.linspace(0, len(X) - 1, min(max_points, len(X))).round().astype(int))
    data = gp.make_data(X[idx], tr.r[idx], gp.capacity_for(len(idx)))
    post, _, _ = learn.fit_model(data, steps)
    return post


def corrected_error(prob: Problem, recs, effs=()) -> float:
    """:func:`multistep_error` on ``recs`` of the approximate model plus the effects ``effs``."""
    n_sub = n_substeps(max(float(np.max(np.diff(r.t))) for r in recs))
    zero = jnp.zeros(len(prob.joints))
    step = step_fn(prob, n_sub, tuple(effs))
    return multistep_error(prob, recs, lambda x, u, dt: step(x, u, zero, dt))
