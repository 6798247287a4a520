r"""``python -m pirem.diagnose``: where do recordings and the approximate model differ, and why.

    python -m pirem.diagnose --approx pendulum --train DIR --test DIR [--out DIR]

1. **Residuals.** For every training transition k the approximate model, started
   from the measured x_k under the recorded u_k, predicts x_{k+1}; the residual
   r_k = x_{k+1} - f^a(x_k, u_k) is what it misses. Its sensitivity
   G_k = d f^a / d Q to a constant extra generalized force Q on each joint over
   the step (by forward-mode autodiff through the RK4 step) turns a candidate
   force into a predicted residual: r_k ~ G_k Q(x_mid,k, u_k), with the force
   evaluated at the midpoint of the measured states (so the measurement noise of
   x_k and x_{k+1} does not correlate with the regressors).
2. **Mismatch.** The velocity residuals, scaled by the noise level (a robust
   estimate from the corrected model's residual), are smoothed over 5 samples;
   where their mean square exceeds 9 (3 sigma) is a mismatch window.
3. **Hypotheses.** Every effect of :mod:`pirem.effects` on every joint is fit by
   linear least squares with its sign constraints (the unilateral spring's
   position by a grid search and a bounded 1-D refinement); the score is the
   gain in the Bayesian information criterion over the current model.
   Effects are accepted greedily, best first, while the gain exceeds
   ``BIC_MIN`` and the effect explains at least ``SHARE_MIN`` of the residual;
   none is accepted when the approximate model already explains the data.
4. **Uncertainty.** A bootstrap over training trajectories refits the accepted
   set; the 2.5-97.5 % percentiles are the intervals.
5. **Held-out fit.** On the --test recordings only: open-loop multi-step
   predictions over ``HORIZON_S`` segments from each measured segment start,
   under the recorded controls; the error is the RMS over segments, steps and
   state coordinates of the error divided by the coordinate's std in the test
   data (normalized multi-step RMSE), for the approximate model (``before``),
   the corrected model (``after``), and the approximate model plus a residual
   GP fit to the same training transitions (``residual_gp``).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import lsq_linear, minimize_scalar

from pirem import approx, effects as fx, recordings
from pirem.effects import Effect
from pirem.errors import UserError, exits_cleanly

BIC_MIN = 30.0          # accept an effect only above this information-criterion gain ...
SHARE_MIN = 0.005       # ... and if it explains at least this share of the residual
MAX_EFFECTS = 3
GRID = 60               # grid points for the unilateral spring's position
HORIZON_S = 1.0         # held-out multi-step prediction horizon
SUBSTEP_S = 0.005       # RK4 substep of the approximate model
WINDOW = 5              # samples averaged when locating mismatch
Z2_MIN = 9.0            # mean squared noise-scaled residual that counts as mismatch
EXCITED_CHI2 = 10.0     # chi^2 improvement that counts a trajectory as exciting an effect
BOOTSTRAP = 100
PARAM_FLOORS = ("stiffness", "coefficient", "gain")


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
        from pirem import plant as plants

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


def effect_forces(model: approx.ApproxModel, effs, x, u, smooth=None):
    """Q (n_joints,) of a list of effects at state x, control u. ``smooth``: per joint, the noise
    std of a measured state, for unilateral springs' expected force (fitting only)."""
    Q = [jnp.zeros((), dtype=x.dtype) for _ in model.joints]
    for e in effs:
        j = model.joints.index(e.joint)
        q = x[model.state_names.index(model.position_of(e.joint))]
        qd = x[model.state_names.index(model.velocity_of(e.joint))]
        s = (smooth or {}).get(e.joint) if e.kind == "unilateral_spring" else None
        Q[j] = Q[j] + fx.force(e, q[None], qd[None], jnp.asarray(u)[None], smooth=s)[0]
    return jnp.stack(Q)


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


# --- least squares over hypotheses ----------------------------------------------------------

class Spec(NamedTuple):
    kind: str
    joint: str
    nl: float | None = None
    side: str | None = None

    @property
    def label(self):
        side = f" ({self.side})" if self.side else ""
        return f"{self.kind}{side} on {self.joint}"


class Design:
    """Whitened velocity residuals y and the columns of candidate effects."""

    def __init__(self, prob: Problem, tr: Transitions, sigma: np.ndarray, rows: np.ndarray | None = None):
        self.prob, self.tr = prob, tr
        self.vel = prob.vel_idx
        self.w = 1.0 / sigma                                   # (n_joints,) per velocity component
        self.rows = np.arange(len(tr.t)) if rows is None else rows
        self.y = (tr.r[self.rows][:, self.vel] * self.w).ravel()
        self.N = self.y.size
        # Stiction: a joint is stuck over a step when its measured velocity stays within
        # 3 noise levels of 0 at both ends; the force that holds it there is the one that
        # cancels the approximate model's predicted velocity change.
        self.stuck, self.hold, self.pos_noise = {}, {}, {}
        for j, joint in enumerate(prob.joints):
            # measurement noise of the midpoint position: the one-step position residual's noise
            # is n_{k+1} - n_k (std sqrt(2) sigma_q); the midpoint's is sigma_q / sqrt(2)
            self.pos_noise[joint] = float(robust_sigma(tr.r[self.rows, prob.pos_idx[j]][:, None])[0] / 2.0)
            v = prob.vel_idx[j]
            v_s = 3.0 * sigma[j] / np.sqrt(2.0)
            x1 = 2.0 * tr.xm[self.rows, v] - tr.x0[self.rows, v]
            self.stuck[joint] = (np.abs(tr.x0[self.rows, v]) < v_s) & (np.abs(x1) < v_s)
            g = tr.G[self.rows, v, j]
            self.hold[joint] = -(tr.pred[self.rows, v] - tr.x0[self.rows, v]) / np.where(np.abs(g) > 1e-12, g, 1e-12)

    def columns(self, spec: Spec) -> np.ndarray:
        tr, prob, rows = self.tr, self.prob, self.rows
        j = prob.joints.index(spec.joint)
        q = tr.xm[rows, prob.pos_idx[j]]
        qd = tr.xm[rows, prob.vel_idx[j]]
        f = np.asarray(fx.features(spec.kind, q, qd, tr.u[rows], spec.nl, spec.side, xp=np,
                                   smooth=self.pos_noise[spec.joint]))   # (n, p)
        if spec.kind == "coulomb_friction":   # stuck: whatever holds the joint, up to F
            st = self.stuck[spec.joint]
            f = f.copy()
            f[st, 0] = np.clip(self.hold[spec.joint][st], -spec.nl, spec.nl)
        g = tr.G[rows][:, self.vel, j] * self.w                                                 # (n, nv)
        return (g[:, :, None] * f[:, None, :]).reshape(self.N, f.shape[1])

    def fit(self, specs: list[Spec]):
        """Bounded linear least squares: coefficients per spec, RSS."""
        if not specs:
            return [], float(self.y @ self.y)
        A = np.concatenate([self.columns(s) for s in specs], axis=1)
        lb = np.concatenate([fx.lower_bounds(s.kind) for s in specs])
        scale = np.maximum(np.sqrt((A ** 2).sum(axis=0)), 1e-12)
        res = lsq_linear(A / scale, self.y, bounds=(lb * scale, np.full_like(lb, np.inf)), method="bvls")
        coef = res.x / scale
        resid = self.y - A @ coef
        out, i = [], 0
        for s in specs:
            k = fx.n_coef(s.kind)
            out.append(tuple(float(c) for c in coef[i:i + k]))
            i += k
        return out, float(resid @ resid)

    def bic(self, rss: float, n_params: int) -> float:
        return self.N * np.log(max(rss, 1e-300) / self.N) + n_params * np.log(self.N)


def n_params(specs) -> int:
    return sum(fx.n_coef(s.kind) + (s.nl is not None) for s in specs)


def best_nl(design: Design, fixed: list[Spec], spec: Spec) -> float:
    """The nonlinear parameter of a candidate: a unilateral spring's position, or Coulomb
    friction's level (a log grid around the level a stiction-free fit gives, then refined)."""
    if spec.kind == "unilateral_spring":
        return best_position(design, fixed, spec.kind, spec.joint, spec.side)
    j = design.prob.joints.index(spec.joint)
    qd = design.tr.xm[design.rows, design.prob.vel_idx[j]]
    # the stiction-free level: least squares on -tanh(qd/eps) alone
    g = design.tr.G[design.rows][:, design.vel, j] * design.w
    f = -np.tanh(qd / fx.COULOMB_EPS)
    a = (g * f[:, None]).ravel()
    F0 = max(float(a @ design.y) / max(float(a @ a), 1e-300), 1e-6)
    grid = F0 * np.geomspace(0.3, 3.0, 25)
    rss = np.array([design.fit(fixed + [spec._replace(nl=F)])[1] for F in grid])
    i = int(np.argmin(rss))
    a_, b_ = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    res = minimize_scalar(lambda F: design.fit(fixed + [spec._replace(nl=F)])[1], bounds=(a_, b_),
                          method="bounded", options={"xatol": 1e-4 * F0})
    return float(res.x) if res.fun <= rss[i] else float(grid[i])


def best_position(design: Design, fixed: list[Spec], kind: str, joint: str, side: str, lo=None, hi=None):
    """The unilateral spring's position: grid over the visited range, then a bounded refinement."""
    j = design.prob.joints.index(joint)
    q = design.tr.xm[design.rows, design.prob.pos_idx[j]]
    if lo is None:
        # the visited range, plus knots just inside the most extreme samples on each side, so a
        # spring touched by a few samples only (barely excited) is on the grid too
        srt = np.sort(q)
        lo, hi = srt[0], srt[-1]
        edge = 0.5 * (srt[1:21] + srt[:20])
        grid = np.unique(np.concatenate([np.linspace(lo, hi, GRID), edge, 0.5 * (srt[-21:-1] + srt[-20:])]))
    else:
        grid = np.linspace(lo, hi, GRID)
    rss = np.array([design.fit(fixed + [Spec(kind, joint, g, side)])[1] for g in grid])
    i = int(np.argmin(rss))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    res = minimize_scalar(lambda g: design.fit(fixed + [Spec(kind, joint, g, side)])[1], bounds=(a, b),
                          method="bounded", options={"xatol": 1e-4 * max(hi - lo, 1e-9)})
    return float(res.x) if res.fun <= rss[i] else float(grid[i])


def candidates(prob: Problem) -> list[Spec]:
    out = []
    for j in prob.joints:
        for kind in fx.KINDS:
            if kind == "actuator_gain" and j != prob.model.actuated:
                continue
            if kind == "unilateral_spring":
                out += [Spec(kind, j, 0.0, "above"), Spec(kind, j, 0.0, "below")]
            elif kind == "coulomb_friction":
                out.append(Spec(kind, j, 1.0))
            else:
                out.append(Spec(kind, j))
    return out


def select(design: Design, log=None):
    """Greedy forward selection by BIC gain. Returns accepted specs (with nl), a table of every
    hypothesis tried, and the per-effect evidence."""
    prob = design.prob
    chosen: list[Spec] = []
    rss0 = design.fit([])[1]
    rss_cur = rss0
    bic_cur = design.bic(rss0, 0)
    tried, evidence = [], []
    for rnd in range(MAX_EFFECTS):
        results = []
        taken = {(s.kind, s.joint, s.side) for s in chosen}
        for cand in candidates(prob):
            if (cand.kind, cand.joint, cand.side) in taken:
                continue
            if cand.nl is not None:
                cand = cand._replace(nl=best_nl(design, chosen, cand))
            coefs, rss = design.fit(chosen + [cand])
            gain = bic_cur - design.bic(rss, n_params(chosen + [cand]))
            share = (rss_cur - rss) / rss0
            e = Effect(cand.kind, cand.joint, coefs[-1], cand.nl, cand.side)
            results.append((gain, share, cand, e, rss))
            tried.append({"round": rnd + 1, "hypothesis": cand.label, "effect": cand.kind, "joint": cand.joint,
                          "coordinate": prob.model.position_of(cand.joint), "params": fx.params(e),
                          "bic_gain": float(gain), "share_explained": float(share)})
        if not results:
            break
        gain, share, cand, e, rss = max(results, key=lambda r: r[0])
        if log:
            log(f"  round {rnd + 1}: best {cand.label}: BIC gain {gain:.1f}, explains {share:.1%}")
        if gain < BIC_MIN or share < SHARE_MIN:
            break
        chosen.append(cand)
        evidence.append({"bic_gain": float(gain), "share_explained": float(share)})
        rss_cur, bic_cur = rss, design.bic(rss, n_params(chosen))
        # Swaps: greedy selection can take an effect that stands in for a better pair (e.g. an actuator
        # gain for viscous damping on a motor-driven joint, next to Coulomb friction); replace any
        # accepted effect by any other candidate while that lowers the criterion.
        if len(chosen) > 1:
            chosen, rss_cur, bic_cur, evidence = _swaps(design, chosen, evidence, bic_cur, rss_cur, rss0, log)
    return chosen, tried, evidence, rss0


def _swaps(design: Design, chosen, evidence, bic_cur, rss_cur, rss0, log):
    prob = design.prob
    improved = True
    while improved:
        improved = False
        for i in range(len(chosen)):
            others = chosen[:i] + chosen[i + 1:]
            taken = {(s.kind, s.joint, s.side) for s in chosen}
            best = None
            for cand in candidates(prob):
                if (cand.kind, cand.joint, cand.side) in taken:
                    continue
                if cand.nl is not None:
                    cand = cand._replace(nl=best_nl(design, others, cand))
                trial = others[:i] + [cand] + others[i:]
                _, rss = design.fit(trial)
                b = design.bic(rss, n_params(trial))
                if b < bic_cur - 1e-9 and (best is None or b < best[0]):
                    best = (b, rss, trial, cand)
            if best is not None:
                if log:
                    log(f"  swap: {chosen[i].label} -> {best[3].label} (BIC {bic_cur - best[0]:.1f} better)")
                evidence = evidence[:i] + [{"bic_gain": float(bic_cur - best[0]) + evidence[i]["bic_gain"],
                                            "share_explained": float((rss_cur - best[1]) / rss0)
                                            + evidence[i]["share_explained"]}] + evidence[i + 1:]
                bic_cur, rss_cur, chosen = best[0], best[1], best[2]
                improved = True
                break
    return chosen, rss_cur, bic_cur, evidence


def fitted(design: Design, specs: list[Spec]) -> list[Effect]:
    coefs, _ = design.fit(specs)
    return [Effect(s.kind, s.joint, c, s.nl, s.side) for s, c in zip(specs, coefs)]


# --- exact refinement and the parameters' standard errors -------------------------------------

def _pack(effs):
    vec, lb = [], []
    for e in effs:
        vec += list(e.coef)
        lb += fx.lower_bounds(e.kind)
    for e in effs:
        if e.nl is not None:
            vec.append(e.nl)
            lb.append(-np.inf)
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
    zero = jnp.zeros(len(prob.joints))
    # Stuck steps of a joint with Coulomb friction are left out: the smooth friction law, started
    # from a noisy velocity near 0, would give them a random sign (the linear fit handles them).
    keep = np.ones(len(tr.t))
    for e in effs:
        if e.kind == "coulomb_friction" and stuck is not None:
            keep[stuck[e.joint]] = 0.0
    keep = jnp.asarray(keep)[:, None]

    # the step starts at a measured state: unilateral springs act through its noise (std sigma_q)
    smooth = {j: np.sqrt(2.0) * s for j, s in (pos_noise or {}).items()}

    def residual(vec):
        step = step_fn(prob, n_sub, tuple(_unpack(effs, vec)), smooth)
        pred = jax.vmap(lambda x, u, dt: step(x, u, zero, dt))(x0, u, dt)
        return ((x1 - pred)[:, vel] * wj * keep).ravel()

    f = jax.jit(residual)
    jac = jax.jit(jax.jacfwd(residual))
    scale = np.maximum(np.abs(vec0), 1e-6)
    from scipy.optimize import least_squares

    res = least_squares(lambda v: np.asarray(f(jnp.asarray(v * scale))),
                        vec0 / scale, jac=lambda v: np.asarray(jac(jnp.asarray(v * scale))) * scale,
                        bounds=(np.where(np.isfinite(lb), lb / scale, -np.inf), np.inf), method="trf",
                        x_scale=1.0, max_nfev=30)
    vec = res.x * scale
    r = np.asarray(f(jnp.asarray(vec)))
    J = np.asarray(jac(jnp.asarray(vec)))
    s2 = float(r @ r) / max(r.size - vec.size, 1)
    kappa = long_run_factor(r.reshape(-1, len(vel)), tr.traj)
    try:
        cov = kappa * s2 * np.linalg.inv(J.T @ J)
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


def _union(a: dict, b: dict, shift: dict) -> dict:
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


# --- uncertainty, excitation, mismatch ---------------------------------------------------------

def _touched(design: Design, spec: Spec) -> bool:
    """Whether the data excite the effect at all (a one-sided spring: some sample beyond its
    position by more than twice the position noise)."""
    if spec.kind != "unilateral_spring":
        return bool(np.any(design.columns(spec)))
    j = design.prob.joints.index(spec.joint)
    q = design.tr.xm[design.rows, design.prob.pos_idx[j]]
    depth = q - spec.nl if spec.side == "above" else spec.nl - q
    return bool(np.any(depth > 2.0 * design.pos_noise[spec.joint]))


def bootstrap(prob, tr, sigma, specs, n_traj, rng, n_boot=BOOTSTRAP):
    """Percentile intervals of every numeric parameter, resampling whole trajectories."""
    if not specs:
        return []
    draws = []
    for _ in range(n_boot):
        pick = rng.integers(0, n_traj, n_traj)
        rows = np.concatenate([np.flatnonzero(tr.traj == i) for i in pick])
        d = Design(prob, tr, sigma, rows)
        cur = list(specs)
        for i, s in enumerate(cur):
            if s.nl is not None:
                j = prob.joints.index(s.joint)
                q = tr.xm[:, prob.pos_idx[j]]
                span = 0.1 * (np.quantile(q, 0.998) - np.quantile(q, 0.002)) if s.kind != "coulomb_friction" \
                    else 0.5 * s.nl
                others = cur[:i] + cur[i + 1:]
                res = minimize_scalar(lambda g: d.fit(others + [s._replace(nl=g)])[1],
                                      bounds=(s.nl - span, s.nl + span), method="bounded")
                cur[i] = s._replace(nl=float(res.x))
        ps = []
        for s_, e in zip(cur, fitted(d, cur)):
            p_ = fx.params(e)
            if not _touched(d, s_):      # not excited at all in this resample: unidentified
                p_ = {key: (v if isinstance(v, str) else np.nan) for key, v in p_.items()}
            ps.append(p_)
        draws.append(ps)
    out = []
    for i in range(len(specs)):
        iv = {}
        for key, v in draws[0][i].items():
            if isinstance(v, str):
                continue
            vals = np.array([dr[i][key] for dr in draws], dtype=float)
            iv[key] = [float(np.nanpercentile(vals, 2.5)), float(np.nanpercentile(vals, 97.5))]
        out.append(iv)
    return out


def contribution(design: Design, e: Effect) -> np.ndarray:
    spec = Spec(e.kind, e.joint, e.nl, e.side)
    return design.columns(spec) @ np.asarray(e.coef)


def excited_trajectories(design: Design, effs: list[Effect], e: Effect, n_traj: int) -> int:
    """Trajectories whose fit improves by more than EXCITED_CHI2 (noise units) with the effect."""
    res = design.y - sum((contribution(design, f) for f in effs), np.zeros(design.N))
    s2 = res @ res / design.N
    c = contribution(design, e)
    row_traj = np.repeat(design.tr.traj[design.rows], len(design.vel))
    count = 0
    for i in range(n_traj):
        m = row_traj == i
        gain = ((res[m] + c[m]) @ (res[m] + c[m]) - res[m] @ res[m]) / s2
        count += int(gain > EXCITED_CHI2)
    return count


def robust_sigma(a: np.ndarray) -> np.ndarray:
    return np.maximum(1.4826 * np.median(np.abs(a - np.median(a, axis=0)), axis=0), 1e-9)


def mismatch_windows(prob: Problem, tr: Transitions, resid_vel: np.ndarray, sigma: np.ndarray, names):
    """Windows where the smoothed squared noise-scaled velocity residual exceeds Z2_MIN."""
    out = []
    kernel = np.ones(WINDOW) / WINDOW
    for i, name in enumerate(names):
        m = tr.traj == i
        t, dt = tr.t[m], tr.dt[m]
        for j, joint in enumerate(prob.joints):
            z2 = (resid_vel[m, j] / sigma[j]) ** 2
            e = np.convolve(z2, kernel, mode="same")
            flag = e > Z2_MIN
            if not flag.any():
                continue
            idx = np.flatnonzero(flag)
            starts = [idx[0]]
            ends = []
            for a, b in zip(idx[:-1], idx[1:]):
                if b - a > 2:
                    ends.append(a)
                    starts.append(b)
            ends.append(idx[-1])
            q = tr.xm[m, prob.pos_idx[j]]
            for a, b in zip(starts, ends):
                out.append({"trajectory": name, "t_start": float(t[a]), "t_end": float(t[b] + dt[b]),
                            "coordinate": prob.model.position_of(joint),
                            "region": [float(q[a:b + 1].min()), float(q[a:b + 1].max())],
                            "peak_z2": float(e[a:b + 1].max())})
    return sorted(out, key=lambda w: -w["peak_z2"])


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
    from pirem import gp, learn

    X = np.concatenate([tr.x0, tr.u[:, None]], axis=1)
    idx = np.unique(np.linspace(0, len(X) - 1, min(max_points, len(X))).round().astype(int))
    data = gp.make_data(X[idx], tr.r[idx], gp.capacity_for(len(idx)))
    post, _, _ = learn.fit_model(data, steps)
    return post


def load_effects(path: str, model: approx.ApproxModel) -> list[Effect]:
    """The accepted effects of a report.json, checked against the approximate model."""
    if not os.path.isfile(path):
        raise UserError(f"--approx-effects {path}: no such file; pass a report.json written by pirem.diagnose")
    try:
        with open(path) as f:
            rep = json.load(f)
        items = rep["effects"]
    except (json.JSONDecodeError, KeyError, TypeError):
        raise UserError(f"--approx-effects {path}: not a pirem.diagnose report (no 'effects' list)") from None
    if rep.get("approx") not in (None, model.name):
        raise UserError(f"--approx-effects {path}: the report is for approximate model '{rep.get('approx')}', "
                        f"the plant's is '{model.name}'")
    out = []
    for k, e in enumerate(items):
        joint = e.get("joint")
        if joint not in model.joints:
            raise UserError(f"--approx-effects {path}: effect {k + 1} acts on joint '{joint}', which model "
                            f"'{model.name}' does not have ({', '.join(model.joints)})")
        try:
            out.append(fx.from_params(e.get("effect"), joint, e.get("params", {})))
        except (KeyError, ValueError, TypeError) as err:
            raise UserError(f"--approx-effects {path}: effect {k + 1} ('{e.get('effect')}') is malformed: "
                            f"{err}") from None
    return out


def corrected_model(model: approx.ApproxModel, effs: list[Effect], tag: str) -> approx.ApproxModel:
    """The approximate model with the effects' forces in its equations of motion."""
    return approx.with_forces(model, f"{model.name}+{tag}", lambda x, u: effect_forces(model, effs, x, u))


# --- the whole diagnosis ---------------------------------------------------------------------

def diagnose(prob: Problem, train, test, seed: int = 0, log=print, with_gp: bool = True) -> dict:
    t0 = time.perf_counter()
    tr = transitions(prob, train)
    names = [r.name for r in train]
    sigma0 = robust_sigma(tr.r[:, prob.vel_idx])
    design = Design(prob, tr, sigma0)
    log(f"{len(train)} training recordings, {len(tr.t)} transitions; {len(test)} test recordings")
    specs, tried, evidence, rss0 = select(design, log=log)
    effs_linear = fitted(design, specs)
    effs, cov, kappa = refine(prob, tr, effs_linear, design.w, design.stuck, design.pos_noise)
    specs = [Spec(e.kind, e.joint, e.nl, e.side) for e in effs]
    # Noise level: the corrected model's one-step residual (robust).
    resid_vel = one_step_residual(prob, tr, effs)[:, prob.vel_idx] if effs else tr.r[:, prob.vel_idx]
    sigma = robust_sigma(resid_vel)
    windows = mismatch_windows(prob, tr, tr.r[:, prob.vel_idx], sigma, names)
    leftover = mismatch_windows(prob, tr, resid_vel, sigma, names)
    # 95 % intervals: the union of the bootstrap over trajectories (shifted from the linear to the
    # refined estimate), the delta-method interval of the exact fit (autocorrelation-corrected) and,
    # for a unilateral spring, the profile-likelihood interval over its position.
    boot = bootstrap(prob, tr, sigma0, [Spec(e.kind, e.joint, e.nl, e.side) for e in effs_linear],
                     len(train), np.random.default_rng(seed))
    std = standard_intervals(effs, cov)
    intervals = []
    for k, (el, e) in enumerate(zip(effs_linear, effs)):
        lin, ref = fx.params(el), fx.params(e)
        shift = {key: ref[key] - lin[key] for key in ref if not isinstance(ref[key], str)}
        iv = _union(boot[k], std[k], shift)
        if e.kind == "unilateral_spring":
            iv = _union(iv, profile_intervals(design, specs, k, kappa), {})
        for key in iv:      # physical bounds (a stiffness or a friction force is not negative)
            if key in PARAM_FLOORS or (key == "force" and e.kind == "coulomb_friction"):
                iv[key][0] = max(iv[key][0], 0.0)
        intervals.append(iv)
    _, rss_final = design.fit(specs)
    effects_out = []
    for k, (s, e) in enumerate(zip(specs, effs)):
        others = specs[:k] + specs[k + 1:]
        drop = design.bic(design.fit(others)[1], n_params(others)) - design.bic(rss_final, n_params(specs))
        effects_out.append({
            "effect": e.kind, "coordinate": prob.model.position_of(e.joint), "joint": e.joint,
            "params": fx.params(e), "units": fx.units(e.kind, prob.is_slide(e.joint)),
            "interval_95": intervals[k], "excited_trajectories": excited_trajectories(design, effs, e, len(train)),
            "of_trajectories": len(train),
            "evidence": {**evidence[k], "bic_gain_drop_one": float(drop)},
            "mjcf": fx.mjcf(e, prob.damping(e.joint)),
        })
    t_fit = time.perf_counter() - t0

    dt_max = max(float(np.max(np.diff(r.t))) for r in test)
    n_sub = n_substeps(dt_max)
    zero = jnp.zeros(len(prob.joints))
    base_step = step_fn(prob, n_sub)
    corr_step = step_fn(prob, n_sub, tuple(effs))
    fit = {"metric": f"normalized multi-step prediction RMSE: open-loop predictions over {HORIZON_S:g} s "
                     f"segments of the test recordings under their recorded controls, error / std of each "
                     f"state coordinate in the test data, RMS over segments, steps and coordinates",
           "before": multistep_error(prob, test, lambda x, u, dt: base_step(x, u, zero, dt)),
           "after": multistep_error(prob, test, lambda x, u, dt: corr_step(x, u, zero, dt))}
    if with_gp:
        from pirem import gp

        post = residual_gp(tr)

        def gp_step(x, u, dt):
            mean, _ = gp.predict(post, jnp.concatenate([x, jnp.atleast_1d(u)]))
            return base_step(x, u, zero, dt) + mean

        fit["residual_gp"] = multistep_error(prob, test, gp_step)
    fit["improvement"] = fit["before"] / max(fit["after"], 1e-12)
    unexplained = []
    if leftover:
        unexplained = [{"windows": leftover[:20], "n_windows": len(leftover),
                        "model": "residual GP (no named effect fits these)"}]
    return {
        "approx": prob.model.name, "approx_source": prob.source, "approx_params": prob.params,
        "train": names, "test": [r.name for r in test], "n_transitions": int(len(tr.t)),
        "one_step_residual_sigma": {prob.model.velocity_of(j): float(s) for j, s in zip(prob.joints, sigma)},
        "effects": effects_out,
        "mismatch": windows[:50], "n_mismatch_windows": len(windows),
        "unexplained": unexplained,
        "fit": fit,
        "candidates": sorted(tried, key=lambda c: (c["round"], -c["bic_gain"])),
        "criteria": {"bic_min": BIC_MIN, "share_min": SHARE_MIN, "window_samples": WINDOW, "z2_min": Z2_MIN},
        "seconds": {"fit": t_fit, "total": time.perf_counter() - t0},
        "_internal": {"tr": tr, "design": design, "effs": effs, "sigma": sigma, "resid_vel": resid_vel},
    }


# --- report -----------------------------------------------------------------------------------

def summary_text(rep: dict) -> str:
    lines = [f"approximate model '{rep['approx']}' ({rep['approx_source']}): "
             f"{len(rep['train'])} training / {len(rep['test'])} test recordings, "
             f"{rep['n_transitions']} training transitions"]
    if rep["mismatch"]:
        w = rep["mismatch"][0]
        lines.append(f"mismatch: {rep['n_mismatch_windows']} windows beyond noise; strongest in {w['trajectory']} "
                     f"{w['t_start']:.2f}-{w['t_end']:.2f} s on {w['coordinate']} "
                     f"(in [{w['region'][0]:.3g}, {w['region'][1]:.3g}])")
    else:
        lines.append("mismatch: none beyond the noise")
    if not rep["effects"]:
        lines.append("effects: none (the approximate model explains the training data)")
    for k, e in enumerate(rep["effects"], 1):
        ps = []
        for key, v in e["params"].items():
            if isinstance(v, str):
                ps.append(f"{key} {v}")
            else:
                iv = e["interval_95"].get(key)
                unit = e["units"].get(key, "")
                ps.append(f"{key} {v:.4g} {unit}" + (f" [{iv[0]:.4g}, {iv[1]:.4g}]" if iv else ""))
        lines.append(f"effect {k}: {e['effect']} on {e['coordinate']}: {', '.join(ps)}; excited in "
                     f"{e['excited_trajectories']}/{e['of_trajectories']} trajectories; BIC gain "
                     f"{e['evidence']['bic_gain']:.0f}, explains {e['evidence']['share_explained']:.0%} of the residual")
        lines.append(f"  MJCF: {e['mjcf']}")
    if rep["unexplained"]:
        lines.append(f"unexplained: {rep['unexplained'][0]['n_windows']} windows still beyond noise after the "
                     f"correction (left to the residual GP)")
    f = rep["fit"]
    gp = f" ; residual GP only {f['residual_gp']:.3f}" if "residual_gp" in f else ""
    lines.append(f"held-out {HORIZON_S:g} s prediction error (normalized RMSE): approximate {f['before']:.3f} -> "
                 f"corrected {f['after']:.3f} ({f['improvement']:.1f}x){gp}")
    return "\n".join(lines)


def plots(rep: dict, prob: Problem, train, test, out: str) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = rep["_internal"]
    tr, design, effs, sigma = it["tr"], it["design"], it["effs"], it["sigma"]
    files = []
    # 1. residual over time, mismatch windows shaded
    n_show = min(4, len(train))
    nj = len(prob.joints)
    fig, axes = plt.subplots(n_show, nj, figsize=(6 * nj, 2.2 * n_show + 0.6), squeeze=False, sharex=False)
    for i in range(n_show):
        m = tr.traj == i
        for j, joint in enumerate(prob.joints):
            ax = axes[i, j]
            ax.plot(tr.t[m], tr.r[m, prob.vel_idx[j]] / sigma[j], "k", lw=0.7, label="approximate model")
            ax.plot(tr.t[m], it["resid_vel"][m, j] / sigma[j], "C2", lw=0.7, label="corrected model")
            for w in rep["mismatch"]:
                if w["trajectory"] == train[i].name and w["coordinate"] == prob.model.position_of(joint):
                    ax.axvspan(w["t_start"], w["t_end"], color="C3", alpha=0.2, lw=0)
            ax.set_ylabel(f"{train[i].name}\n{prob.model.velocity_of(joint)} residual / sigma", fontsize=7)
            if i == 0:
                ax.legend(fontsize=7, loc="upper right")
            ax.set_xlabel("t [s]")
    fig.suptitle("One-step residual / noise (shaded: mismatch beyond noise)", fontsize=10)
    fig.tight_layout()
    files.append(os.path.join(out, "residual_over_time.png"))
    fig.savefig(files[-1], dpi=90)
    plt.close(fig)

    # 2. per effect: the generalized force residual against its variable, with the fitted term
    if effs:
        fig, axes = plt.subplots(1, len(effs), figsize=(5.5 * len(effs), 4), squeeze=False)
        for k, e in enumerate(effs):
            ax = axes[0, k]
            j = prob.joints.index(e.joint)
            g = tr.G[:, prob.vel_idx, j] * design.w                      # (n, nv)
            others = [f for f in effs if f is not e]
            rest = design.y - sum((contribution(design, f) for f in others), np.zeros(design.N))
            rest = rest.reshape(-1, len(prob.vel_idx))
            Qhat = (g * rest).sum(1) / np.maximum((g * g).sum(1), 1e-12)   # per-sample force estimate
            var = fx.natural_variable(e.kind)
            xs = {"q": tr.xm[:, prob.pos_idx[j]], "qd": tr.xm[:, prob.vel_idx[j]], "u": tr.u}[var]
            ax.plot(xs, Qhat, ".", ms=1.5, color="0.5", alpha=0.5, label="residual as a force")
            x_lo, x_hi = np.percentile(xs, [1, 99])
            if e.nl is not None:   # the spring's location, what lies beyond it, as much before it
                depth = max(xs.max() - e.nl, 0.0) if e.side == "above" else max(e.nl - xs.min(), 0.0)
                width = max(0.5, 2.0 * depth)
                x_lo, x_hi = (e.nl - width, e.nl + depth) if e.side == "above" else (e.nl - depth, e.nl + width)
            x_lo, x_hi = max(x_lo, xs.min()), min(x_hi, xs.max())
            grid = np.linspace(x_lo, x_hi, 400)
            q = grid if var == "q" else np.zeros_like(grid)
            qd = grid if var == "qd" else np.zeros_like(grid)
            u = grid if var == "u" else np.zeros_like(grid)
            ax.plot(grid, np.asarray(fx.force(e, q, qd, u, xp=np)), "C3", lw=2, label="fitted")
            name = {"q": prob.model.position_of(e.joint), "qd": prob.model.velocity_of(e.joint), "u": "u"}[var]
            ax.set_xlabel(name)
            ax.set_xlim(x_lo, x_hi)
            ax.set_ylabel(f"generalized force on {e.joint} [{'N' if prob.is_slide(e.joint) else 'N m'}]")
            inside = (xs >= x_lo) & (xs <= x_hi)
            lo, hi = np.percentile(Qhat[inside], [0.5, 99.5])
            pad = 0.2 * (hi - lo + 1e-9)
            ax.set_ylim(lo - pad, hi + pad)
            ax.set_title(f"{e.kind} on {prob.model.position_of(e.joint)}", fontsize=9)
            ax.legend(fontsize=7)
        fig.tight_layout()
        files.append(os.path.join(out, "effects.png"))
        fig.savefig(files[-1], dpi=90)
        plt.close(fig)

    # 3. a held-out segment: measured, approximate, corrected; the one where the approximate
    #    model's one-step residual is largest (the mismatch), from 1 s before it
    tt = transitions(prob, test)
    z = np.abs(tt.r[:, prob.vel_idx] / sigma).max(axis=1)
    k = int(np.argmax(z))
    r = test[int(tt.traj[k])]
    dt = np.median(np.diff(r.t))
    k_local = int(np.searchsorted(r.t, tt.t[k]))
    s0 = max(0, k_local - int(round(HORIZON_S / dt)))
    r = recordings.Recording(r.name, r.t[s0:] - 0.0, r.x[s0:], r.u[s0:])
    H = min(len(r.t) - 1, max(2, int(round(2 * HORIZON_S / dt))))
    n_sub = n_substeps(float(np.max(np.diff(r.t))))
    zero = jnp.zeros(len(prob.joints))
    sims = {}
    for label, step in (("approximate", step_fn(prob, n_sub)), ("corrected", step_fn(prob, n_sub, tuple(effs)))):
        x = jnp.asarray(r.x[0])
        xs = [np.asarray(x)]
        f = jax.jit(lambda x, u, dt, step=step: step(x, u, zero, dt))
        for k in range(H):
            x = f(x, r.u[k], r.t[k + 1] - r.t[k])
            xs.append(np.asarray(x))
        sims[label] = np.array(xs)
    d = len(prob.model.state_names)
    fig, axes = plt.subplots(1, d, figsize=(4 * d, 3.2), squeeze=False)
    for c, name in enumerate(prob.model.state_names):
        ax = axes[0, c]
        ax.plot(r.t[:H + 1], r.x[:H + 1, c], "k.", ms=3, label="measured (held out)")
        ax.plot(r.t[:H + 1], sims["approximate"][:, c], "C0--", label="approximate model")
        ax.plot(r.t[:H + 1], sims["corrected"][:, c], "C3", label="corrected model")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(name)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"held out, {r.name} from t = {r.t[0]:.2f} s: open-loop prediction under the recorded controls",
                 fontsize=10)
    fig.tight_layout()
    files.append(os.path.join(out, "heldout_prediction.png"))
    fig.savefig(files[-1], dpi=90)
    plt.close(fig)
    return files


def parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m pirem.diagnose", description=__doc__.split("\n\n")[0],
                                epilog="Recordings: CSV/.npz files with t, the state columns and u (see pirem/recordings.py).")
    p.add_argument("--approx", required=True, help="approximate model name (pendulum, cartpole) or an MJCF plant path")
    p.add_argument("--train", required=True, help="directory of recordings to fit")
    p.add_argument("--test", required=True, help="directory of recordings used only to score")
    p.add_argument("--out", help="output directory (default runs/diagnose-<time>); must not exist or be empty")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.add_argument("--no-gp", action="store_true", help="skip the residual-GP comparison")
    p.add_argument("--no-plots", action="store_true")
    return p.parse_args(argv)


@exits_cleanly
def main(argv=None):
    args = parse_args(argv)
    prob = resolve_approx(args.approx)
    names = prob.model.state_names
    train = recordings.load_dir(args.train, names, "--train")
    test = recordings.load_dir(args.test, names, "--test")
    out = args.out or os.path.join("runs", f"diagnose-{time.strftime('%Y%m%d-%H%M%S')}")
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
        raise UserError(f"--out {out}: exists and is not an empty directory; pass a new one")
    rep = diagnose(prob, train, test, seed=args.seed, with_gp=not args.no_gp, log=print)
    parent = os.path.dirname(os.path.abspath(out))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".diagnose-", dir=parent)
    try:
        figs = [] if args.no_plots else plots(rep, prob, train, test, tmp)
        public = {k: v for k, v in rep.items() if not k.startswith("_")}
        public["plots"] = [os.path.basename(f) for f in figs]
        with open(os.path.join(tmp, "report.json"), "w") as f:
            json.dump(public, f, indent=2)
        if os.path.isdir(out):
            os.rmdir(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(summary_text(rep))
    print(f"report: {os.path.join(out, 'report.json')} (+ {len(figs)} plots) in {rep['seconds']['total']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
