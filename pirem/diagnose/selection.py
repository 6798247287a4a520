"""Effect selection: linear least squares over hypotheses, scored by the BIC gain
(step 3 of the method in :mod:`pirem.diagnose`)."""
from __future__ import annotations

from collections import OrderedDict
from typing import NamedTuple

import numpy as np
from scipy.optimize import lsq_linear, minimize_scalar

from pirem import effects as fx
from pirem.diagnose.criteria import (
    BIC_MIN,
    DELAY_MIN_SAMPLES,
    GRID,
    MAX_DELAY_SAMPLES,
    MAX_EFFECTS,
    SHARE_MIN,
)
from pirem.diagnose.problem import Problem, Transitions, delayed_input, param_sensitivity, robust_sigma
from pirem.effects import Effect

# --- least squares over hypotheses ----------------------------------------------------------

class Spec(NamedTuple):
    kind: str
    joint: str
    nl: float | None = None
    side: str | None = None
    actuator: str | None = None   # actuator_gain: which actuator
    param: str | None = None      # parameter: which constant, and its value in the model
    nominal: float | None = None

    @property
    def label(self):
        if fx.kind(self.kind).constant:
            return f"parameter {self.param}"
        side = f" ({self.side})" if self.side else ""
        act = f" of actuator {self.actuator}" if self.actuator else ""
        return f"{self.kind}{act}{side} on {self.joint}"

    @property
    def key(self) -> tuple:
        """What tells two hypotheses apart (a location searched on a grid does not)."""
        return self.kind, self.joint, self.side, self.actuator, self.param

    @classmethod
    def of(cls, e) -> "Spec":
        """The hypothesis a fitted :class:`Effect` is an instance of."""
        return cls(e.kind, e.joint, e.nl, e.side, e.actuator, e.param, e.nominal)

    def lower_bounds(self) -> list[float]:
        """The coefficients' physical lower bounds: the kind's sign constraints; a constant's
        change no lower than its nominal value's negative (a mass, an inertia, an armature,
        a length stays >= 0)."""
        if fx.kind(self.kind).constant and self.nominal is not None:
            return [-abs(float(self.nominal))]
        return fx.lower_bounds(self.kind)

    def effect(self, coef) -> Effect:
        return Effect(self.kind, self.joint, tuple(coef), self.nl, self.side, self.actuator, self.param, self.nominal)


CACHE_BYTES = 512 * 2 ** 20   # a design's cache of columns and offsets


def _nbytes(value) -> int:
    return int(getattr(value, "nbytes", 0)) or 64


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
        """(N, n_coef) the whitened velocity change per unit of each coefficient (cached per spec:
        the searches refit the same hypotheses many times)."""
        return self._cached(("columns", spec), lambda: self._columns(spec))

    def _cached(self, key, make):
        """A least-recently-used cache of up to :data:`CACHE_BYTES` of arrays. The searches come
        back to the same grid points with other effects fixed: a six-joint servo arm's selection
        computed 42,480 columns for 5,117 hypotheses when the cache was cleared at 512 entries."""
        cache = self.__dict__.setdefault("_cache", OrderedDict())
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
        value = cache[key] = make()
        self._cache_bytes = getattr(self, "_cache_bytes", 0) + _nbytes(value)
        while self._cache_bytes > CACHE_BYTES and len(cache) > 1:
            _, old = cache.popitem(last=False)
            self._cache_bytes -= _nbytes(old)
        return value

    def _columns(self, spec: Spec) -> np.ndarray:
        tr, prob, rows, kind = self.tr, self.prob, self.rows, fx.kind(spec.kind)
        if kind.constant:   # d x_{k+1} / d constant, whitened: the column of its change
            S = param_sensitivity(prob, tr, spec.param)
            return (S[rows][:, self.vel] * self.w).reshape(self.N, 1)
        j = prob.joints.index(spec.joint)
        q = tr.xm[rows, prob.pos_idx[j]]
        qd = tr.xm[rows, prob.vel_idx[j]]
        u = prob.actuator_input(tr.u[rows], spec.actuator) if kind.actuator else q * 0.0
        f = np.asarray(fx.features(spec.kind, q, qd, u, spec.nl, spec.side, xp=np,
                                   smooth=self.pos_noise[spec.joint]))   # (n, p)
        if kind.stiction:   # stuck: whatever holds the joint, up to F
            st = self.stuck[spec.joint]
            f = f.copy()
            f[st, 0] = np.clip(self.hold[spec.joint][st], -spec.nl, spec.nl)
        g = self.sensitivity(spec)                                                              # (n, nv)
        return (g[:, :, None] * f[:, None, :]).reshape(self.N, f.shape[1])

    def sensitivity(self, spec: Spec) -> np.ndarray:
        """(n, nv) the whitened velocity change per unit of the effect's force law: a joint
        effect's generalized force on its joint (G), a command-path effect's change of its
        actuator's input (Gu: through MuJoCo's own actuator law, e.g. a servo's kp)."""
        tr, rows = self.tr, self.rows
        if fx.kind(spec.kind).actuator:
            return tr.Gu[rows][:, self.vel, self.prob.actuator_index(spec.actuator)] * self.w
        return tr.G[rows][:, self.vel, self.prob.joints.index(spec.joint)] * self.w

    def offset(self, spec: Spec) -> np.ndarray:
        """(N,) the whitened velocity change of the part of an effect that has no coefficient: a
        control delay's (its delay is its nonlinear parameter); zero for every other kind."""
        if not fx.kind(spec.kind).delayed:
            return np.zeros(self.N)
        return self._cached(("offset", spec), lambda: self._offset(spec))

    def _offset(self, spec: Spec) -> np.ndarray:
        tr, rows = self.tr, self.rows
        dc = delayed_input(self.prob, spec.effect(()), tr.u[rows], tr.u_hist[rows], tr.dt[rows])
        return (self.sensitivity(spec) * dc[:, None]).ravel()

    def contribution(self, spec: Spec, coef) -> np.ndarray:
        """(N,) the whitened velocity change an effect with these coefficients explains."""
        return self.columns(spec) @ np.asarray(coef, float) + self.offset(spec)

    def fit(self, specs: list[Spec]):
        """Bounded linear least squares: coefficients per spec, RSS."""
        if not specs:
            return [], float(self.y @ self.y)
        y = self.y - sum((self.offset(s) for s in specs), np.zeros(self.N))
        A = np.concatenate([self.columns(s) for s in specs], axis=1)
        lb = np.concatenate([s.lower_bounds() for s in specs])
        if A.shape[1]:
            scale = np.maximum(np.sqrt((A ** 2).sum(axis=0)), 1e-12)
            res = lsq_linear(A / scale, y, bounds=(lb * scale, np.full_like(lb, np.inf)), method="bvls")
            coef = res.x / scale
        else:
            coef = np.zeros(0)
        resid = y - A @ coef
        out, i = [], 0
        for s in specs:
            k = fx.n_coef(s.kind)
            out.append(tuple(float(c) for c in coef[i:i + k]))
            i += k
        return out, float(resid @ resid)

    def bic(self, rss: float, n_params: int) -> float:
        return self.N * np.log(max(rss, 1e-300) / self.N) + n_params * np.log(self.N)


def plausible(spec: Spec, coef, dt: float | None = None) -> bool:
    """Whether a fitted candidate is the physics it names: a dead band's fraction is near 1 (a
    band as wide as the commands with a fraction f is an actuator gain of 1 - f, not a dead band);
    a delay at least DELAY_MIN_SAMPLES of the sample period ``dt`` (a shorter one stands in for the
    small difference between an implicit joint damping and the same force applied explicitly)."""
    if fx.kind(spec.kind).delayed and dt is not None and (spec.nl or 0.0) < DELAY_MIN_SAMPLES * dt:
        return False
    return fx.kind(spec.kind).plausible(coef)


def n_params(specs) -> int:
    return sum(fx.n_coef(s.kind) + (s.nl is not None) for s in specs)


def grid_then_refine(rss_at, grid, xatol: float | None = None) -> float:
    """The minimiser of ``rss_at`` over ``grid``, refined by a bounded 1-D search between the best
    point's neighbours (kept only if it does better than that grid point)."""
    rss = np.array([rss_at(v) for v in grid])
    i = int(np.argmin(rss))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    res = minimize_scalar(rss_at, bounds=(a, b), method="bounded",
                          **({} if xatol is None else {"options": {"xatol": xatol}}))
    return float(res.x) if res.fun <= rss[i] else float(grid[i])


def best_nl(design: Design, fixed: list[Spec], spec: Spec) -> float:
    """The nonlinear parameter of a candidate: a unilateral spring's position, a delay, a dead
    band's width, or Coulomb friction's level (a log grid around the level a stiction-free fit
    gives), each on a grid, then refined (:func:`grid_then_refine`)."""
    nl = fx.kind(spec.kind).nl
    if nl == "position":
        return best_position(design, fixed, spec.kind, spec.joint, spec.side)

    def rss_at(v):
        return design.fit(fixed + [spec._replace(nl=v)])[1]

    if nl == "delay":   # a grid of a tenth of a sample up to MAX_DELAY_SAMPLES
        dt = float(np.median(design.tr.dt[design.rows]))
        return grid_then_refine(rss_at, dt * np.linspace(0.0, MAX_DELAY_SAMPLES, 10 * MAX_DELAY_SAMPLES + 1),
                                1e-4 * dt)
    if nl == "width":   # a log grid of widths up to the largest input the actuator received
        top = float(np.max(np.abs(design.prob.actuator_input(design.tr.u[design.rows], spec.actuator))))
        return grid_then_refine(rss_at, max(top, 1e-6) * np.geomspace(0.01, 0.9, 30))
    j = design.prob.joints.index(spec.joint)
    qd = design.tr.xm[design.rows, design.prob.vel_idx[j]]
    # the stiction-free level: least squares on -tanh(qd/eps) alone
    g = design.tr.G[design.rows][:, design.vel, j] * design.w
    f = -np.tanh(qd / fx.COULOMB_EPS)
    a = (g * f[:, None]).ravel()
    F0 = max(float(a @ design.y) / max(float(a @ a), 1e-300), 1e-6)
    return grid_then_refine(rss_at, F0 * np.geomspace(0.3, 3.0, 25), 1e-4 * F0)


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
    return grid_then_refine(lambda g: design.fit(fixed + [Spec(kind, joint, g, side)])[1], grid,
                            1e-4 * max(hi - lo, 1e-9))


def candidates(prob: Problem) -> list[Spec]:
    """Every hypothesis: each force law on each joint, each actuator's gain, each model constant.
    (A filtered actuator's command-path effects are not sought: its activation carries earlier
    commands, which a one-step linearization does not see.)"""
    out = []
    for j in (j for j in prob.joints if j not in prob.still):   # a joint that never moves shows nothing
        for kind in fx.KINDS.values():
            if kind.constant:   # once per constant, on the joint it moves most (below)
                continue
            if kind.actuator:
                out += [Spec(kind.name, j, kind.nl_start, actuator=a) for a in prob.actuators
                        if prob.actuator_joint(a) == j and not prob.filtered(a)]
            else:
                out += [Spec(kind.name, j, kind.nl_start, side) for side in kind.sides]
    for name, value in prob.constants.items():
        joint = prob.param_joint(name)
        if joint not in prob.still:
            out.append(Spec(fx.PARAMETER, joint, param=name, nominal=value))
    return out


def select(design: Design, log=None):
    """Greedy forward selection by BIC gain. Returns accepted specs (with nl), a table of every
    hypothesis tried, and the per-effect evidence."""
    chosen: list[Spec] = []
    rss0 = design.fit([])[1]
    rss_cur = rss0
    bic_cur = design.bic(rss0, 0)
    tried, evidence = [], []
    for rnd in range(MAX_EFFECTS):
        results, table = one_round(design, chosen, rnd + 1, rss0)
        tried += table
        if not results:
            break
        gain, share, cand, e, rss, of_left = max(results, key=lambda r: r[0])
        if log:
            log(f"  round {rnd + 1}: best {cand.label}: BIC gain {gain:.1f}, explains {share:.1%} "
                f"({of_left:.1%} of what the effects before it left)")
        if gain < BIC_MIN or of_left < SHARE_MIN:   # a second effect beside a large first one is small in rss0
            break
        chosen.append(cand)
        evidence.append({"bic_gain": float(gain), "share_explained": float(share)})
        rss_cur, bic_cur = rss, design.bic(rss, n_params(chosen))
        # Swaps: greedy selection can take an effect that stands in for a better pair (e.g. an actuator
        # gain for viscous damping on a motor-driven joint, next to Coulomb friction); replace any
        # accepted effect by any other candidate while that lowers the criterion.
        if len(chosen) > 1:
            chosen, rss_cur, bic_cur, evidence = _swaps(design, chosen, evidence, bic_cur, rss_cur, rss0, log)
            chosen, rss_cur = renewed_shapes(design, chosen, rss_cur, log)
            bic_cur = design.bic(rss_cur, n_params(chosen))
    return chosen, tried, evidence, rss0


def renewed_shapes(design: Design, chosen: list[Spec], rss_cur: float, log=None) -> tuple[list[Spec], float]:
    """Each chosen effect's nonlinear parameter (:func:`best_nl`) fitted again beside the effects
    chosen after it, kept where that lowers the residual: an effect chosen first absorbs part of
    what a later one explains (a wall spring's position shifted by the linear spring beside it),
    and a later round would otherwise fit what that stale value leaves."""
    out = list(chosen)
    for i, spec in enumerate(chosen):
        if spec.nl is None:
            continue
        others = out[:i] + out[i + 1:]
        trial = out[:i] + [spec._replace(nl=best_nl(design, others, spec))] + out[i + 1:]
        rss = design.fit(trial)[1]
        if rss < rss_cur:
            if log:
                log(f"  {spec.label}: its {fx.kind(spec.kind).nl} {spec.nl:.4g} -> {trial[i].nl:.4g} beside the rest")
            out, rss_cur = trial, rss
    return out, rss_cur


def one_round(design: Design, chosen: list[Spec], rnd: int, rss0: float, only=None):
    """Every candidate not yet chosen (and, given ``only``, with ``only(spec)`` true) fitted beside
    ``chosen``: (gain, share, spec, effect, rss, share of what ``chosen`` left) for each plausible
    one, and the table of all of them for the report (round ``rnd``). The BIC gain is against
    ``chosen`` alone; the shares are of the approximate model's residual sum of squares ``rss0``."""
    prob = design.prob
    rss_cur = design.fit(chosen)[1] if chosen else rss0
    bic_cur = design.bic(rss_cur, n_params(chosen))
    results, tried = [], []
    taken = {s.key for s in chosen}
    for cand in candidates(prob):
        if cand.key in taken or (only is not None and not only(cand)):
            continue
        if cand.nl is not None:
            cand = cand._replace(nl=best_nl(design, chosen, cand))
        coefs, rss = design.fit(chosen + [cand])
        gain = bic_cur - design.bic(rss, n_params(chosen + [cand]))
        share = (rss_cur - rss) / rss0
        e = cand.effect(coefs[-1])
        ok = plausible(cand, coefs[-1], float(np.median(design.tr.dt)))
        if ok:
            results.append((gain, share, cand, e, rss, (rss_cur - rss) / rss_cur))
        tried.append({"round": rnd, "hypothesis": cand.label, "effect": cand.kind, "joint": cand.joint,
                      "coordinate": prob.model.position_of(cand.joint), "params": fx.params(e),
                      "bic_gain": float(gain), "share_explained": float(share),
                      **({} if ok else {"implausible": "a dead band's fraction outside 0.5-1.5, or a delay "
                                                       "under 5 % of a sample"})})
    return results, tried


def _swaps(design: Design, chosen, evidence, bic_cur, rss_cur, rss0, log):
    prob = design.prob
    improved = True
    while improved:
        improved = False
        for i in range(len(chosen)):
            others = chosen[:i] + chosen[i + 1:]
            taken = {s.key for s in chosen}
            best = None
            for cand in candidates(prob):
                if cand.key in taken:
                    continue
                if cand.nl is not None:
                    cand = cand._replace(nl=best_nl(design, others, cand))
                trial = others[:i] + [cand] + others[i:]
                coefs, rss = design.fit(trial)
                if not plausible(cand, coefs[i], float(np.median(design.tr.dt))):
                    continue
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
    return [s.effect(c) for s, c in zip(specs, coefs)]


