"""Held-out scoring: open-loop multi-step prediction error on the test recordings for the
approximate, the corrected and the residual-GP model (step 5 of :mod:`pirem.diagnose`)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pirem import gp, learn
from pirem.diagnose.criteria import DELAY_HISTORY, HORIZON_S
from pirem.diagnose.problem import (
    Problem,
    Transitions,
    control_history,
    delay_forces,
    effect_vector,
    n_substeps,
    predict,
    step_fn,
    with_effect_vector,
)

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


def open_loop(prob: Problem, x0, us, dts, effs=(), add=None, u_hist0=None, act0=None) -> np.ndarray:
    """Open-loop predictions (m, H, d) of the model with the effects from x0 (m, d) under us
    (m, H[, n_act]) over dts (m, H); ``add(x, u) -> dx`` (batched, JAX-traceable) is added after
    every step (a residual GP's mean); ``u_hist0`` (m, DELAY_HISTORY[, n_act]): the controls before
    the first, most recent first (a delay's; default the first held). The analytic model runs as
    one compiled scan, an MJCF one step by step in MuJoCo (``act0``: (m, na) its actuators'
    activations at x0, carried along)."""
    us = np.asarray(us, float)
    if u_hist0 is None:
        u_hist0 = np.repeat(us[:, :1], DELAY_HISTORY, axis=1)
    if prob.mj is not None:
        x, out, hist, act = np.asarray(x0, float), [], np.asarray(u_hist0, float), act0
        for h in range(us.shape[1]):
            if act is None:
                xn = predict(prob, x, us[:, h], dts[:, h], effs, u_hist=hist)
            else:
                xn, act = prob.steps.step(x, us[:, h], dts[:, h], tuple(effs), u_hist=hist, act=act, return_act=True)
            x = xn + (0.0 if add is None else np.asarray(add(x, us[:, h])))
            hist = np.concatenate([us[:, h:h + 1], hist[:, :-1]], axis=1)
            out.append(x)
        return np.stack(out, axis=1)
    roll = analytic_roll(prob, tuple(effs), n_substeps(float(np.max(dts))), add)
    return np.asarray(roll(*(np.asarray(a, dtype=np.float64) for a in (x0, us, dts, u_hist0)), effect_vector(effs)))


_ROLLS: dict = {}   # (id(prob), the effects' structure, n_sub) -> (prob, roll): kept while prob is the same object


def analytic_roll(prob: Problem, effs: tuple, n_sub: int, add=None):
    """The compiled open-loop rollout of the analytic model with the effects, ``roll(x0, us, dts,
    hist0, vec)`` (:func:`open_loop`'s arrays, time second): the fitted values ``vec``
    (:func:`effect_vector`) are an input, so one program serves every fit; without ``add`` it
    is built once per problem and structure of effects (kinds, joints, sides, constants' names
    and nominal values), so later calls reuse its traced programs."""
    if add is None:
        key = (id(prob), n_sub, tuple((e.kind, e.joint, e.side, e.actuator, e.param, e.nominal, e.nl is None)
                                      for e in effs))
        hit = _ROLLS.get(key)
        if hit is not None and hit[0] is prob:
            return hit[1]
        if len(_ROLLS) >= 64:
            _ROLLS.clear()
        roll = _analytic_roll(prob, effs, n_sub, None)
        _ROLLS[key] = (prob, roll)
        return roll
    return _analytic_roll(prob, effs, n_sub, add)


def _analytic_roll(prob: Problem, effs: tuple, n_sub: int, add):
    @jax.jit
    def roll(x0, us, dts, hist0, vec):
        fitted = with_effect_vector(effs, vec)
        step = step_fn(prob, n_sub, fitted)

        def body(carry, ud):
            x, hist = carry
            Q = delay_forces(prob, fitted, ud[0], hist, ud[1], xp=jnp)
            xn = jax.vmap(step)(x, ud[0], Q, ud[1])
            if add is not None:
                xn = xn + add(x, ud[0])
            return (xn, jnp.concatenate([ud[0][:, None], hist[:, :-1]], axis=1)), xn
        _, xs = jax.lax.scan(body, (x0, hist0), (jnp.swapaxes(us, 0, 1), dts.T))
        return jnp.swapaxes(xs, 0, 1)
    return roll


def multistep_error(prob: Problem, recs, effs=(), add=None, horizon_s=HORIZON_S) -> float:
    """Normalized multi-step RMSE on segments of the recordings of the model with the effects
    (and ``add``, :func:`open_loop`)."""
    return float(np.sqrt(np.mean(segment_errors(prob, recs, effs, add, horizon_s))))


def segment_errors(prob: Problem, recs, effs=(), add=None, horizon_s=HORIZON_S) -> np.ndarray:
    """(n_segments,) the mean squared normalized error of each held-out segment
    (:func:`multistep_error` is the root of their mean)."""
    err = segment_residuals(prob, recs, effs, add, horizon_s)(effect_vector(effs))
    return np.minimum(err ** 2, 1e6).reshape(len(err), -1).mean(axis=1)


def segment_residuals(prob: Problem, recs, effs=(), add=None, horizon_s=HORIZON_S):
    """``errors(vec) -> (n_segments, H, n_moving)``: the normalized open-loop errors of the model
    with the effects at the values ``vec`` (:func:`effect_vector`) on the recordings' segments
    (:func:`segments`; each coordinate over its spread in the recordings, joints that never move
    left out, a diverged prediction 1e3). The analytic model's rollout is compiled once."""
    segs = segments(recs, horizon_s)
    H = min(h for _, _, h in segs)
    x0 = np.stack([recs[i].x[s] for i, s, _ in segs])
    us = np.stack([recs[i].u[s:s + H] for i, s, _ in segs])
    u_hist0 = np.stack([control_history(recs[i].u)[s] for i, s, _ in segs])
    dts = np.stack([np.diff(recs[i].t[s:s + H + 1]) for i, s, _ in segs])
    act0 = None
    if prob.mj is not None and prob.mj.na:
        acts = [prob.steps.activations(r.x, r.u, r.t) for r in recs]
        act0 = np.stack([acts[i][s] for i, s, _ in segs])
    meas = np.stack([recs[i].x[s + 1:s + H + 1] for i, s, _ in segs])
    std = np.maximum(np.concatenate([r.x for r in recs]).std(axis=0), 1e-9)
    idx = prob.moving_idx   # a joint that never moves has no spread to normalize by: left out
    if prob.mj is None:
        roll = analytic_roll(prob, tuple(effs), n_substeps(float(np.max(dts))), add)
        args = [np.asarray(a, dtype=np.float64) for a in (x0, us, dts, u_hist0)]

        def predicted(vec):
            return np.asarray(roll(*args, np.asarray(vec, dtype=np.float64)))
    else:
        def predicted(vec):
            return open_loop(prob, x0, us, dts, with_effect_vector(tuple(effs), vec), add, u_hist0, act0)

    def errors(vec):
        with np.errstate(over="ignore", invalid="ignore"):
            err = ((predicted(vec) - meas) / std)[..., idx]
        return np.where(np.isfinite(err), err, 1e3)
    return errors


def residual_gp(tr: Transitions, max_points=128, steps=50):
    """A residual GP on (x_k, u_k) -> r_k, as PI-REM would learn it (no physics), on 128 evenly
    spaced transitions (PI-REM's own default cap, gp.max_points)."""
    X = np.concatenate([tr.x0, tr.u.reshape(len(tr.u), -1)], axis=1)
    idx = np.unique(np.linspace(0, len(X) - 1, min(max_points, len(X))).round().astype(int))
    data = gp.make_data(X[idx], tr.r[idx], gp.capacity_for(len(idx)))
    post, _, _ = learn.fit_model(data, steps)
    return post


def corrected_error(prob: Problem, recs, effs=()) -> float:
    """:func:`multistep_error` on ``recs`` of the approximate model plus the effects ``effs``."""
    return multistep_error(prob, recs, effs)
