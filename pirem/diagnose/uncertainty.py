"""Uncertainty, excitation and mismatch: the bootstrap, which trajectories excite an effect,
the robust noise level and the mismatch windows (steps 2 and 4 of :mod:`pirem.diagnose`)."""
from __future__ import annotations

import numpy as np
from scipy.optimize import minimize_scalar

from pirem import effects as fx
from pirem.diagnose.criteria import BOOTSTRAP, EXCITED_CHI2, SMOOTH_RATIO_MAX, WINDOW, Z2_MIN
from pirem.diagnose.problem import Problem, Transitions, one_step_residual
from pirem.diagnose.selection import Design, Spec, fitted, n_params
from pirem.effects import Effect

# --- uncertainty, excitation, mismatch ---------------------------------------------------------

def _touched(design: Design, spec: Spec) -> bool:
    """Whether the data excite the effect at all (a one-sided spring: some sample beyond its
    position by more than twice the position noise)."""
    kind = fx.kind(spec.kind)
    if kind.delayed:
        return bool(np.any(design.offset(spec)))
    if kind.nl != "position":
        return bool(np.any(design.columns(spec)))
    j = design.prob.joints.index(spec.joint)
    q = design.tr.xm[design.rows, design.prob.pos_idx[j]]
    depth = q - spec.nl if spec.side == "above" else spec.nl - q
    return bool(np.any(depth > 2.0 * design.pos_noise[spec.joint]))


def resample_rows(tr: Transitions, n_traj: int, rng) -> np.ndarray:
    """One bootstrap resample of the transitions: whole trajectories drawn with replacement, or,
    from a single recording, a moving-block bootstrap over time (blocks of ~n^(1/3) consecutive
    transitions, at least 5, drawn with replacement until n are taken), so that the residuals'
    serial correlation stays inside each block and the intervals are not degenerate."""
    if n_traj > 1:
        pick = rng.integers(0, n_traj, n_traj)
        return np.concatenate([np.flatnonzero(tr.traj == i) for i in pick])
    n = len(tr.t)
    block = min(n, max(5, int(round(n ** (1 / 3)))))
    starts = rng.integers(0, n - block + 1, int(np.ceil(n / block)))
    return np.concatenate([np.arange(s, s + block) for s in starts])[:n]


def bootstrap(prob, tr, sigma, specs, n_traj, rng, n_boot=BOOTSTRAP):
    """Percentile intervals of every numeric parameter over :func:`resample_rows` resamples."""
    if not specs:
        return []
    draws = []
    for _ in range(n_boot):
        d = Design(prob, tr, sigma, resample_rows(tr, n_traj, rng))
        cur = list(specs)
        for i, s in enumerate(cur):
            if s.nl is not None:
                j = prob.joints.index(s.joint)
                q = tr.xm[:, prob.pos_idx[j]]
                span = 0.1 * (np.quantile(q, 0.998) - np.quantile(q, 0.002)) \
                    if fx.kind(s.kind).nl == "position" else 0.5 * s.nl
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
    return design.contribution(Spec.of(e), e.coef)


def exact_evidence(design: Design, effs: list[Effect], n_traj: int) -> tuple[list[float], list[int]]:
    """Per refined effect: its drop-one BIC gain and the training trajectories it excites (fit
    improved by more than EXCITED_CHI2 noise units with it), from the exact one-step residual
    around the refined model. The linear design is linearized at the approximate model and
    misjudges an effect that moves the model far from it (two 22 ms servo latencies: at the
    refined delays its RSS is 10x the exact one). Dropping an effect refits the others'
    coefficients to first order (a Gauss-Newton step on the design's columns); steps where a
    joint with Coulomb friction is stuck are left out, as in the refinement."""
    prob, tr, rows = design.prob, design.tr, design.rows
    keep = np.ones(len(rows), bool)
    for e in effs:
        if fx.kind(e.kind).stiction:
            keep &= ~design.stuck[e.joint]
    if not keep.any():   # stuck throughout: every step counts
        keep[:] = True

    def resid(es) -> np.ndarray:
        return (one_step_residual(prob, tr, es)[rows][:, design.vel] * design.w)[keep]

    r_all = resid(effs)
    N, rss_all = r_all.size, float(np.sum(r_all ** 2))
    bic = lambda rss, specs: N * np.log(max(rss, 1e-300) / N) + n_params(specs) * np.log(N)  # noqa: E731
    specs = [Spec.of(e) for e in effs]
    traj = tr.traj[rows][keep]
    drops, excited = [], []
    for k in range(len(effs)):
        r_wo = resid(effs[:k] + effs[k + 1:])
        others = specs[:k] + specs[k + 1:]
        cols = [design.columns(s).reshape(len(rows), len(design.vel), -1)[keep] for s in others
                if fx.n_coef(s.kind)]   # a delay has no coefficient to refit
        C = np.concatenate([c.reshape(r_wo.size, c.shape[-1]) for c in cols], axis=1) if cols \
            else np.zeros((r_wo.size, 0))
        flat = r_wo.ravel()
        if C.shape[1]:
            flat = flat - C @ np.linalg.lstsq(C, flat, rcond=None)[0]
        drops.append(float(bic(float(flat @ flat), others) - bic(rss_all, specs)))
        gain = np.array([np.sum(r_wo[traj == i] ** 2) - np.sum(r_all[traj == i] ** 2) for i in range(n_traj)])
        excited.append(int(np.sum(gain / (rss_all / N) > EXCITED_CHI2)))
    return drops, excited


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




def von_neumann_ratio(res: np.ndarray, traj: np.ndarray) -> np.ndarray:
    """Per column of res (n, k): sum of squared successive differences over the sum of squares
    (each recording's mean removed, differences within recordings). Measurement noise gives 2
    (white) to 3 (the one-step residual's n_{k+1} - n_k); a mismatch that changes smoothly with
    the state (a force the model lacks) gives far less, because it cancels in the differences."""
    num, den = np.zeros(res.shape[1]), np.zeros(res.shape[1])
    for i in np.unique(traj):
        r = res[traj == i]
        r = r - r.mean(axis=0)
        num += (np.diff(r, axis=0) ** 2).sum(axis=0)
        den += (r * r).sum(axis=0)
    return num / np.maximum(den, 1e-300)


def smooth_mismatch(prob: Problem, tr: Transitions, resid_vel: np.ndarray) -> list[dict]:
    """A mismatch spread over the whole recordings sets the noise level the windows are measured
    against, so no window flags it; its residual is smooth in time, which noise is not. One entry
    per joint whose corrected velocity residual has a von Neumann ratio below SMOOTH_RATIO_MAX."""
    out = []
    for j, ratio in enumerate(von_neumann_ratio(resid_vel, tr.traj)):
        if ratio < SMOOTH_RATIO_MAX:
            v = prob.model.velocity_of(prob.joints[j])
            out.append({"coordinate": prob.model.position_of(prob.joints[j]), "von_neumann_ratio": float(ratio),
                        "model": "residual GP (no named effect fits it)",
                        "why": f"the one-step residual on {v} is smooth in time (von Neumann ratio {ratio:.2f}; "
                               f"measurement noise alone gives 2-3): a mismatch spread over the recordings"})
    return out
