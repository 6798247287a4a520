"""The command path: what an actuator's own law receives when a delay, a gain or a dead band acts
on the command before it (:mod:`pirem.actuators`)."""
from __future__ import annotations

import numpy as np

from pirem import effects as fx
from pirem.diagnose.criteria import DELAY_HISTORY
from pirem.effects import Effect


def delayed_weights(tau, dt, n: int = DELAY_HISTORY, xp=np):
    """(len(dt), n + 1) weights of u_k, u_{k-1}, ..., u_{k-n} in the mean over the sample period of
    a zero-order-held control delayed by tau: hat functions of tau / dt - i, i.e. a delay between
    two whole samples interpolates linearly between them (tau = 0.3 dt: 0.7 u_k + 0.3 u_{k-1})."""
    s = xp.asarray(tau) / xp.asarray(dt)
    i = xp.arange(n + 1) * 1.0
    return xp.maximum(0.0, 1.0 - xp.abs(s[:, None] - i[None, :]))


def delayed_input(prob, e: Effect, u, u_hist, dt, xp=np, at: tuple | None = None):
    """(n,) how much a control delay tau (``e.nl``) changes what the actuator's law receives on
    average over the sample: sum_i w_i(tau) c_{k-i} - c_k (:func:`delayed_weights`; c: the
    actuator's input, :meth:`Problem.actuator_input`); ``at``: (a, b), instead its mean over that
    part of the sample (fractions; one physics step's), of the command current tau earlier (a
    servo stiff enough to follow within a sample feels when the late command arrives, not only
    its average; the mean keeps it continuous in tau).
    ``u_hist``: (n, DELAY_HISTORY[, n_act]) the earlier controls, most recent first; ``xp``:
    jax.numpy inside a traced refinement."""
    if prob.mj is None:   # an analytic model's u is its force, not clamped
        now, past = xp.asarray(u), xp.asarray(u_hist)
    else:
        now = prob.actuator_input(u, e.actuator)
        past = np.stack([prob.actuator_input(u_hist[:, i], e.actuator) for i in range(u_hist.shape[1])], axis=1)
    if at is not None:   # the mean over [t0, t1) of c_{k-m}, m = ceil((tau - t) / dt) (0 once t >= tau)
        dt = xp.asarray(dt)
        t0, t1 = at[0] * dt, at[1] * dt
        both = xp.concatenate([xp.asarray(now)[:, None], past], axis=1)
        total = xp.zeros(dt.shape)
        last = both.shape[1] - 1
        for m in range(last + 1):
            lo = e.nl - m * dt if m < last else t0 - 1.0
            hi = t1 + 1.0 if m == 0 else e.nl - (m - 1) * dt
            total = total + xp.clip(xp.minimum(hi, t1) - xp.maximum(lo, t0), 0.0, None) * both[:, m]
        return total / (t1 - t0) - now
    w = delayed_weights(e.nl, dt, past.shape[1], xp=xp)
    return w[:, 0] * now + (w[:, 1:] * past).sum(axis=1) - now


def commanded(prob, effs, u, u_hist, dt, at: tuple | None = None) -> np.ndarray:
    """(n, n_actuators) the ctrl an MJCF model's actuators receive when the command path has the
    effects: each actuator's input (:meth:`Problem.actuator_input`, clamped to its ctrlrange),
    delayed first (a late command), then changed by its gain and dead-band effects
    (c + Q(c), the kinds' force laws in the control's units). MuJoCo then applies the actuator's
    own transmission, gain, bias and force limits to it. ``at``: a delay's command over that
    part of the sample (:func:`delayed_input`), else its average over the sample."""
    n = len(dt)
    ctrl = np.stack([prob.actuator_input(u, a) for a in prob.actuators], axis=1).reshape(n, -1)
    zero = np.zeros(n)
    acts = [e for e in effs if fx.kind(e.kind).actuator]
    for e in sorted(acts, key=lambda e: not fx.kind(e.kind).delayed):
        a = prob.actuator_index(e.actuator)
        if fx.kind(e.kind).delayed:
            ctrl[:, a] += delayed_input(prob, e, u, u_hist, dt, at=at)
        else:
            ctrl[:, a] += np.asarray(fx.force(e, zero, zero, ctrl[:, a], xp=np))
    return ctrl
