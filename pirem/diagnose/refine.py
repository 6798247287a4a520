"""The exact (nonlinear) refinement of the accepted effects and their standard errors,
and profile-likelihood intervals (step 4 of :mod:`pirem.diagnose`)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.optimize import least_squares

from pirem.diagnose import effects as fx
from pirem.diagnose.effects import Effect
from pirem.diagnose.problem import Problem, Transitions, delay_forces, n_substeps, predict, step_fn
from pirem.diagnose.selection import Design, Spec

# --- exact refinement and the parameters' standard errors -------------------------------------

def _pack(effs):
    vec, lb = [], []
    for e in effs:
        vec += list(e.coef)
        # a constant stays positive (a mass at least 5 % of its nominal; an armature at least 0)
        lb += [-0.95 * e.nominal if e.nominal > 0 else -e.nominal] if e.kind == "parameter" \
            else fx.lower_bounds(e.kind)
    for e in effs:
        if e.nl is not None:
            vec.append(e.nl)
            lb.append(0.0 if e.kind == "deadzone" else -np.inf)
    return np.array(vec, float), np.array(lb, float)


def _unpack(effs, vec):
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
           pos_noise: dict | None = None):
    """Nonlinear least squares on the exact one-step residual of the corrected model (RK4, the
    forces evaluated along the step rather than once at its midpoint), from the linear estimates.
    Returns the refined effects and the covariance of the packed parameter vector, scaled by the
    residual's variance and its long-run (autocorrelation) factor."""
    if not effs:
        return effs, None, 1.0
    vec0, lb = _pack(effs)
    n_sub = n_substeps(tr.dt.max())
    x0, u, dt = jnp.asarray(tr.x0), jnp.asarray(tr.u), jnp.asarray(tr.dt)
    x1 = jnp.asarray(2.0 * tr.xm - tr.x0)
    vel, wj = np.array(prob.vel_idx), jnp.asarray(w)
    # Stuck steps of a joint with Coulomb friction are left out: the smooth friction law, started
    # from a noisy velocity near 0, would give them a random sign (the linear fit handles them).
    keep = np.ones(len(tr.t))
    for e in effs:
        if e.kind == "coulomb_friction" and stuck is not None:
            keep[stuck[e.joint]] = 0.0
    keep = jnp.asarray(keep)[:, None]

    # the step starts at a measured state: unilateral springs act through its noise (std sigma_q)
    smooth = {j: np.sqrt(2.0) * s for j, s in (pos_noise or {}).items()}

    if prob.mj is None:   # the analytic model: the residual and its Jacobian through JAX
        u_prev = jnp.asarray(tr.u if tr.u_prev is None else tr.u_prev)

        def residual(vec):
            fitted = tuple(_unpack(effs, vec))
            step = step_fn(prob, n_sub, fitted, smooth)
            Q = delay_forces(prob, fitted, u, u_prev, dt, xp=jnp)
            pred = jax.vmap(step)(x0, u, Q, dt)
            return ((x1 - pred)[:, vel] * wj[None, :] * keep).ravel()

        f_jax, jac_jax = jax.jit(residual), jax.jit(jax.jacfwd(residual))
        f = lambda vec: np.asarray(f_jax(jnp.asarray(vec)))  # noqa: E731
        jac = lambda vec: np.asarray(jac_jax(jnp.asarray(vec)))  # noqa: E731
    else:                 # an MJCF model: MuJoCo's prediction, its Jacobian by differences
        x1_np, keep_np = np.asarray(x1), np.asarray(keep)

        def f(vec):
            pred = predict(prob, tr.x0, tr.u, tr.dt, _unpack(effs, vec), smooth, u_prev=tr.u_prev)
            return ((x1_np - pred)[:, vel] * np.asarray(w)[None, :] * keep_np).ravel()

        def jac(vec):
            cols = []
            for i in range(vec.size):
                h = 1e-6 * max(abs(vec[i]), 1e-3)
                e = np.zeros(vec.size)
                e[i] = h
                cols.append((f(vec + e) - f(vec - e)) / (2 * h))
            return np.stack(cols, axis=1)
    scale = np.maximum(np.abs(vec0), 1e-6)
    res = least_squares(lambda v: f(v * scale), vec0 / scale, jac=lambda v: jac(v * scale) * scale,
                        bounds=(np.where(np.isfinite(lb), lb / scale, -np.inf), np.inf), method="trf",
                        x_scale=1.0, max_nfev=30)
    vec = res.x * scale
    r = f(vec)
    J = jac(vec)
    s2 = float(r @ r) / max(r.size - vec.size, 1)
    kappa = long_run_factor(r.reshape(-1, len(vel)), tr.traj)
    try:   # (J^T J)^{-1} by a Cholesky solve; not positive definite: no standard errors
        cov = kappa * s2 * cho_solve(cho_factor(J.T @ J), np.eye(vec.size))
    except np.linalg.LinAlgError:
        cov = None
    return _unpack(effs, [float(v) for v in vec]), cov, kappa


def standard_intervals(effs, cov, z: float = 1.96):
    """95 % intervals of the physical parameters from the covariance (delta method)."""
    if cov is None:
        return [{} for _ in effs]
    vec, _ = _pack(effs)

    def phys(v):
        return [fx.params(e) for e in _unpack(effs, list(v))]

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
    for key in set(a) | set(b):
        lo, hi = [], []
        if key in a:
            lo.append(a[key][0] + shift.get(key, 0.0))
            hi.append(a[key][1] + shift.get(key, 0.0))
        if key in b:
            lo.append(b[key][0])
            hi.append(b[key][1])
        out[key] = [float(min(lo)), float(max(hi))]
    return out


