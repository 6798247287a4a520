"""Joint positions smoothed by the recorded velocities: the exact refinement's starting states.

A one-step residual evaluates the force laws at the *measured* state x_k, so a position-dependent
law (a spring, a one-sided stop, gravity) sees the position's measurement noise in its regressor
— an errors-in-variables fit, which attenuates a stiffness and shifts a stop's position (seed
4700's barely excited stop: 27 % soft, met 9 mrad early, with the noise 10 mrad and the stop
reached by 30 mrad). Where velocities are logged too, they say how each position moves between
samples, whatever the dynamics: q_{k+1} = q_k + ∫ v dt. A fixed-interval (Rauch-Tung-Striebel)
smoother of that kinematic model against the measured positions gives positions with a fraction
of the noise, without assuming any force law. The noise levels come from the data: with
d_k = q_{k+1} - q_k - ∫v (the measurement noise e of q, the integral's error w),
var d = 2 σ_q² + σ_w², and w is the velocity noise through the integral (:func:`noise_levels`).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Smoothed(NamedTuple):
    q: np.ndarray          # (T,) smoothed positions
    sigma_meas: float      # measured position's noise std, estimated
    sigma_smooth: float    # the smoothed position's std (median over the recording)


def increments(t: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(T-1,) ∫_{t_k}^{t_{k+1}} v dt from samples of v: the four-point rule (cubic through
    v_{k-1}..v_{k+2}, error O(dt^5)) inside, the trapezoid at the ends. Uniform dt assumed for the
    four-point rule; where the neighbouring steps differ by over 1 %, the trapezoid is used."""
    dt = np.diff(t)
    inc = 0.5 * dt * (v[:-1] + v[1:])
    if len(v) >= 4:
        k = np.arange(1, len(v) - 2)
        four = dt[k] * (-v[k - 1] + 13.0 * v[k] + 13.0 * v[k + 1] - v[k + 2]) / 24.0
        uniform = (np.abs(dt[k - 1] - dt[k]) < 0.01 * dt[k]) & (np.abs(dt[k + 1] - dt[k]) < 0.01 * dt[k])
        inc[k] = np.where(uniform, four, inc[k])
    return inc


def _robust_var(a: np.ndarray) -> float:
    return float((1.4826 * np.median(np.abs(a - np.median(a)))) ** 2)


def noise_levels(ds: list[np.ndarray], vs: list[np.ndarray], dt: float) -> tuple[float, float]:
    """(σ_q², σ_w²) of one joint's recordings (pooled). σ_w² is the velocity noise's share of the
    four-point increment, (0.77 dt σ_v)² (its weights' norm: √340 / 24); σ_v from the velocity's
    fourth differences (70 σ_v² of noise; a motion at a few Hz sampled at 50 adds 1 % of that),
    robustly, so that a contact's jolt does not count. σ_q² from var d = 2 σ_q² + σ_w², robustly.
    (σ_w² is four orders of magnitude below σ_q² here: the autocovariances of d cannot give it.)"""
    d4 = np.concatenate([np.diff(v, 4) for v in vs if len(v) > 4])
    s_v = _robust_var(d4) / 70.0 if d4.size else 0.0
    s_w = max((0.77 * dt) ** 2 * s_v, 1e-300)
    s_q = max(0.5 * (_robust_var(np.concatenate(ds)) - s_w), 1e-300)
    return s_q, s_w


def rts(y: np.ndarray, inc: np.ndarray, r: float, s: float) -> tuple[np.ndarray, np.ndarray]:
    """Smoothed means and variances of x_k for x_{k+1} = x_k + inc_k + w (var s), y_k = x_k + e
    (var r): a Kalman filter forward and the Rauch-Tung-Striebel pass back."""
    n = len(y)
    m, P = np.empty(n), np.empty(n)
    mp, Pp = y[0], 1e6 * r
    for k in range(n):
        K = Pp / (Pp + r)
        m[k] = mp + K * (y[k] - mp)
        P[k] = (1.0 - K) * Pp
        if k < n - 1:
            mp, Pp = m[k] + inc[k], P[k] + s
    ms, Ps = m.copy(), P.copy()
    for k in range(n - 2, -1, -1):
        G = P[k] / (P[k] + s)
        ms[k] = m[k] + G * (ms[k + 1] - m[k] - inc[k])
        Ps[k] = P[k] + G * G * (Ps[k + 1] - P[k] - s)
    return ms, Ps


def log_likelihood(ys: list[np.ndarray], incs: list[np.ndarray], r: float, s: np.ndarray) -> np.ndarray:
    """The Kalman filter's innovation log-likelihood of the recordings ``ys`` for each process
    noise variance in ``s`` (a grid, vectorized), the measurement noise variance ``r`` fixed."""
    s = np.asarray(s, float)
    ll = np.zeros_like(s)
    for y, inc in zip(ys, incs):
        m, P = np.full_like(s, y[0]), np.full_like(s, r)   # the first sample starts the filter
        for k in range(1, len(y)):
            mp, Pp = m + inc[k - 1], P + s
            S = Pp + r
            e = y[k] - mp
            ll -= 0.5 * (np.log(S) + e * e / S)
            K = Pp / S
            m, P = mp + K * e, (1.0 - K) * Pp
    return ll


def smooth_joint(recs_t: list[np.ndarray], recs_q: list[np.ndarray], recs_v: list[np.ndarray]) -> list[Smoothed]:
    """One joint's positions in each recording, smoothed by its velocities. The noise levels are
    pooled over the recordings: σ_q² and the velocity noise's share of σ_w² from
    :func:`noise_levels`; σ_w² itself, which also holds the integral's own error (a zero-order
    hold's control puts a kink in v at every sample: 0.1-0.3 mrad a step on arm2, ten times the
    velocity noise's share there), by maximum likelihood on a grid from that share up to σ_q²."""
    incs = [increments(t, v) for t, v in zip(recs_t, recs_v)]
    ds = [np.diff(q) - inc for q, inc in zip(recs_q, incs)]
    dt = float(np.median(np.concatenate([np.diff(t) for t in recs_t])))
    s_q, s_w0 = noise_levels(ds, recs_v, dt)
    ys = [np.asarray(q, float) for q in recs_q]
    grid = np.geomspace(s_w0, max(s_q, 2.0 * s_w0), 25)
    s_w = float(grid[int(np.argmax(log_likelihood(ys, incs, s_q, grid)))])
    out = []
    for y, inc in zip(ys, incs):
        ms, Ps = rts(y, inc, s_q, s_w)
        out.append(Smoothed(ms, float(np.sqrt(s_q)), float(np.sqrt(np.median(Ps)))))
    return out
