"""The exact (nonlinear) refinement of the accepted effects and their standard errors,
and profile-likelihood intervals (step 4 of :mod:`pirem.diagnose`)."""
from __future__ import annotations

import io
import logging

import jax
import jax.numpy as jnp
import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.optimize import least_squares

from pirem import effects as fx
from pirem.arrays import device
from pirem.diagnose.problem import (
    Problem,
    Transitions,
    delay_forces,
    effect_vector,
    n_substeps,
    predict,
    step_fn,
    with_effect_vector,
)
from pirem.diagnose.selection import Design, Spec
from pirem.effects import Effect

# --- exact refinement and the parameters' standard errors -------------------------------------

def packed(effs):
    """The effects' values (:func:`effect_vector`) and their lower bounds."""
    lb = []
    for e in effs:
        # a constant stays positive (a mass at least 5 % of its nominal; an armature at least 0)
        lb += [-0.95 * e.nominal if e.nominal > 0 else -e.nominal] if fx.kind(e.kind).constant \
            else fx.lower_bounds(e.kind)
    lb += [fx.kind(e.kind).nl_lower for e in effs if e.nl is not None]
    return effect_vector(effs), np.array(lb, float)


def long_run_factor(res: np.ndarray, traj: np.ndarray, max_lag: int = 5) -> float:
    """1 + 2 sum of the residual's autocorrelations (lags 1..max_lag, within trajectories): how much
    correlated noise inflates the variance of a least-squares estimate over white noise."""
    num = np.zeros(max_lag)
    den = 0.0
    for i in np.unique(traj):
        r = res[traj == i]
        r = r - r.mean(axis=0)
        den += float((r * r).sum())
        for lag in range(1, max_lag + 1):
            num[lag - 1] += float((r[lag:] * r[:-lag]).sum())
    rho = num / max(den, 1e-300)
    return float(max(1.0, 1.0 + 2.0 * rho.sum()))


def refine(prob: Problem, tr: Transitions, effs: list[Effect], w: np.ndarray, stuck: dict | None = None,
           pos_noise: dict | None = None, smoothed: bool = False):
    """Nonlinear least squares on the exact one-step residual of the corrected model (RK4, the
    forces evaluated along the step rather than once at its midpoint), from the linear estimates.
    Returns the refined effects and the covariance of the packed parameter vector, scaled by the
    residual's variance and its long-run (autocorrelation) factor.

    With ``smoothed``, the fit starts each step at the velocity-smoothed positions (below; the
    caller chooses, :func:`pirem.diagnose.core.refined`); the covariance is then that
    of the same estimate with the steps started at the *measured* states, whose residual counts
    the positions' noise as noise: the smoothed positions' own errors are correlated along the
    motion (the increments' rule misses a zero-order hold's kinks) and biased the estimates by
    about 0.1 % on arm2, where the smoothed fit's intervals, 0.1 % wide, held the truth for 59
    of seed 4800's 71 parameters."""
    if not effs:
        return effs, None, 1.0
    vec0, lb = packed(effs)
    # the linear fit of a constant is unbounded (its refinement keeps it positive): start inside
    bounded = np.isfinite(lb)
    vec0 = vec0.copy()
    vec0[bounded] = np.maximum(vec0[bounded], lb[bounded] + 1e-6 * np.maximum(np.abs(lb[bounded]), 1e-9))
    n_sub = n_substeps(tr.dt.max())
    x1 = device(2.0 * tr.xm - tr.x0)
    # smoothed: each step starts at x_k with its positions smoothed by the recorded velocities, so
    # that a position-dependent law sees a fraction of the position's noise (errors in variables:
    # :mod:`pirem.diagnose.kinematic`); the target x_{k+1} stays as measured.
    smoothed = smoothed and tr.x0_smooth is not None
    start = tr.x0_smooth if smoothed else tr.x0
    u, dt = device(tr.u), device(tr.dt)
    vel, wj = np.array(prob.vel_idx), device(w, np.float64)
    # Stuck steps of a joint with Coulomb friction are left out: the smooth friction law, started
    # from a noisy velocity near 0, would give them a random sign (the linear fit handles them).
    keep = np.ones(len(tr.t))
    for e in effs:
        if fx.kind(e.kind).stiction and stuck is not None:
            keep[stuck[e.joint]] = 0.0
    keep = device(keep[:, None])

    # the step's start carries noise: unilateral springs act through it (std: the smoothed
    # position's, or the measured one's sigma_q)
    if smoothed:
        smooth = {j: float(np.median(tr.pos_sd[:, n])) for n, j in enumerate(prob.joints)}
    else:
        smooth = {j: np.sqrt(2.0) * s for j, s in (pos_noise or {}).items()}

    if prob.mj is None:   # the analytic model: the residual and its Jacobian through JAX
        # The recordings and the noise levels go in as inputs, not as constants: one program for
        # every run's data of one shape and effect structure, which the persistent cache holds.
        smoothed_joints, sd = fx.smooth_inputs(smooth)
        data = (u, device(tr.u_hist), dt, x1, wj, keep, device(sd))

        def residual(vec, x0, data):
            u_, u_hist_, dt_, x1_, wj_, keep_, sd = data
            fitted = tuple(with_effect_vector(effs, vec))
            step = step_fn(prob, n_sub, fitted, dict(zip(smoothed_joints, sd)))
            Q = delay_forces(prob, fitted, u_, u_hist_, dt_, xp=jnp)
            pred = jax.vmap(step)(x0, u_, Q, dt_)
            return ((x1_ - pred)[:, vel] * wj_[None, :] * keep_).ravel()

        f_jax, jac_jax = jax.jit(residual), jax.jit(jax.jacfwd(residual))
        f = lambda vec, x0=device(start): np.asarray(f_jax(device(vec), x0, data))  # noqa: E731
        jac = lambda vec, x0=device(start): np.asarray(jac_jax(device(vec), x0, data))  # noqa: E731
    else:                 # an MJCF model: MuJoCo's prediction, fitted by mujoco.sysid
        return _refine_sysid(prob, tr, start, effs, vec0, lb, x1, keep, w, smooth)
    scale = np.maximum(np.abs(vec0), 1e-6)
    res = least_squares(lambda v: f(v * scale), vec0 / scale, jac=lambda v: jac(v * scale) * scale,
                        bounds=(np.where(np.isfinite(lb), lb / scale, -np.inf), np.inf), method="trf",
                        x_scale=1.0, max_nfev=30)
    vec = res.x * scale
    measured = device(tr.x0)
    r = f(vec, measured)
    J = jac(vec, measured)
    s2 = float(r @ r) / max(r.size - vec.size, 1)
    kappa = long_run_factor(r.reshape(-1, len(vel)), tr.traj)
    try:   # (J^T J)^{-1} by a Cholesky solve; not positive definite: no standard errors
        cov = kappa * s2 * cho_solve(cho_factor(J.T @ J), np.eye(vec.size))
    except np.linalg.LinAlgError:
        cov = None
    return with_effect_vector(effs, [float(v) for v in vec]), cov, kappa


def _refine_sysid(prob: Problem, tr: Transitions, start, effs, vec0, lb, x1, keep, w, smooth):
    """The exact refinement of an MJCF model's effects on ``mujoco.sysid``: one sysid Parameter
    per coefficient (a constant's change, a delay, a spring's stiffness, ...) with its bounds,
    ``sysid.optimize`` (MuJoCo's own least squares, its Jacobian by batched differences of
    MuJoCo's one-step predictions) and ``sysid.calculate_intervals`` for the covariance, scaled by
    the residual's long-run factor. What sysid does not do, this module keeps: which effects, and
    the residual is one-step (from every measured state), not a whole simulated trajectory."""
    from mujoco import sysid

    vel, w, x1, keep = np.array(prob.vel_idx), np.asarray(w), np.asarray(x1), np.asarray(keep)

    def one(vec, x0=start):
        pred = predict(prob, x0, tr.u, tr.dt, with_effect_vector(effs, vec), smooth, u_hist=tr.u_hist, act=tr.act)
        return ((x1 - pred)[:, vel] * w[None, :] * keep).ravel()

    def residual(x, _params, x0=start):   # sysid's residual_fn: x (p,) or (p, k) for a batch of differences
        if x.ndim == 1:
            return [one(x, x0)], None, None
        return [np.stack([one(x[:, i], x0) for i in range(x.shape[1])], axis=1)], None, None

    names = [f"{k}:{e.kind}:{e.joint}:{i}" for k, e in enumerate(effs) for i in range(fx.n_coef(e.kind))]
    names += [f"{k}:{e.kind}:{e.joint}:nl" for k, e in enumerate(effs) if e.nl is not None]
    scale = np.maximum(np.abs(vec0), 1e-6)
    span = 1e4 * scale   # MuJoCo's least squares takes finite boxes only: 10^4 times the linear estimate
    params = sysid.ParameterDict({n: sysid.Parameter(n, nominal=v, min_value=lo if np.isfinite(lo) else v - d,
                                                     max_value=v + d)
                                  for n, v, lo, d in zip(names, vec0, lb, span)})
    # The regularizer grows tenfold per rejected step (MuJoCo's default, 10^0.1, spent ~100 residual
    # evaluations climbing from 1e-6 when the linear estimate was already the optimum: 17 now).
    # At most 10 Levenberg-Marquardt iterations from the linear estimates (a dry friction's level
    # and scale trade off along a flat valley where MuJoCo's optimizer would creep on for 20 more
    # at a change of the objective below 1e-6 of itself), steps below 1e-4 of the scale stop it.
    # sysid warns (through absl, into the run's log) of a nominal "at (or essentially at)" a box
    # bound, relative to the box's width: a box 10^4 times the estimate wide puts any estimate
    # near a bound at 0 (the friction 0.44 N m of a [0, 4445] box, arm_friction seed 3). The
    # steps are scaled by ``x_scale``, not by the box, so that is not the stall it warns of.
    absl_log = logging.getLogger("absl")
    level = absl_log.level
    absl_log.setLevel(logging.ERROR)
    try:
        best, _ = sysid.optimize(params, residual, optimizer="mujoco", verbose=False, max_iters=10, mu_factor=10.0,
                                 x_scale=scale, eps=1e-6, xtol=1e-4, output=io.StringIO())
    finally:
        absl_log.setLevel(level)
    vec = best.as_vector()
    r = one(vec, tr.x0)   # the covariance from the measured starts (:func:`refine`)
    kappa = long_run_factor(r.reshape(-1, len(vel)), tr.traj)
    h = 1e-6 * scale   # the Jacobian at the optimum, central differences (one batch each way)
    plus, minus = (residual(vec[:, None] + s * np.diag(h), None, tr.x0)[0][0] for s in (1.0, -1.0))
    J = (plus - minus) / (2.0 * h)[None, :]
    sigma, _ = sysid.calculate_intervals([r], J)
    cov = kappa * sigma if np.all(np.isfinite(sigma)) and np.all(np.diag(sigma) >= 0) else None
    return with_effect_vector(effs, [float(v) for v in vec]), cov, kappa


def standard_intervals(effs, cov, z: float = 1.96):
    """95 % intervals of the physical parameters from the covariance (delta method)."""
    if cov is None:
        return [{} for _ in effs]
    vec, _ = packed(effs)

    def phys(v):
        return [fx.params(e) for e in with_effect_vector(effs, list(v))]

    base = phys(vec)
    out = []
    for k, e in enumerate(effs):
        iv = {}
        for key, val in base[k].items():
            if isinstance(val, str):
                continue
            g = np.zeros(vec.size)
            for i in range(vec.size):
                h = 1e-6 * max(abs(vec[i]), 1e-3)
                vp = vec.copy()
                vp[i] += h
                g[i] = (phys(vp)[k][key] - val) / h
            se = float(np.sqrt(max(g @ cov @ g, 0.0)))
            if np.isfinite(se) and z * se <= max(abs(val), 1e-9):
                iv[key] = [val - z * se, val + z * se]
            # else: the linearization says nothing useful (a barely touched spring's position and
            # stiffness are nearly collinear); the bootstrap and the profile give the interval
        out.append(iv)
    return out


def profile_intervals(design: Design, specs: list[Spec], k: int, kappa: float, chi2: float = 3.84,
                      n_grid: int = 61) -> dict:
    """A unilateral spring's position and stiffness trade off when it is barely touched (a
    spring a few mrad later and stiffer fits almost as well). Profile likelihood: over a grid of
    positions the linear fit gives the stiffness and the RSS; the positions whose RSS is within
    chi2 * kappa * s^2 of the best, and the stiffnesses (+- 1.96 standard errors) they take, are
    the intervals."""
    s0 = specs[k]
    _, rss_min = design.fit(specs)
    s2 = rss_min / design.N
    j = design.prob.joints.index(s0.joint)
    q = design.tr.xm[design.rows, design.prob.pos_idx[j]]
    span = 0.05 * (q.max() - q.min())
    grid = np.linspace(s0.nl - span, s0.nl + span, n_grid)
    ok_pos, ks = [], []
    for g in grid:
        trial = specs[:k] + [s0._replace(nl=g)] + specs[k + 1:]
        coefs, rss = design.fit(trial)
        if rss - rss_min <= chi2 * kappa * s2:
            ok_pos.append(g)
            col = design.columns(trial[k])[:, 0]
            se = np.sqrt(kappa * s2 / max(float(col @ col), 1e-300))
            ks += [coefs[k][0] - 1.96 * se, coefs[k][0] + 1.96 * se]
    if not ok_pos:
        return {}
    return {"position": [float(min(ok_pos)), float(max(ok_pos))], "stiffness": [float(min(ks)), float(max(ks))]}


def union_intervals(a: dict, b: dict, shift: dict) -> dict:
    out = {}
    for key in list(a) + [k for k in b if k not in a]:     # a's order, then b's: never a set's, whose
        # order changes with the process's string hash seed (and with it every draw made per key)
        lo, hi = [], []
        if key in a:
            lo.append(a[key][0] + shift.get(key, 0.0))
            hi.append(a[key][1] + shift.get(key, 0.0))
        if key in b:
            lo.append(b[key][0])
            hi.append(b[key][1])
        out[key] = [float(min(lo)), float(max(hi))]
    return out


