"""Multi-step evidence for an effect too weak for the one-step criterion (step 3b of
:mod:`pirem.diagnose`).

The selection scores a hypothesis by the one-step residual, the equation error in Ljung's
terms. A small effect that acts the same way on every sample -- a pole's dry friction of 2 %
of its motor's force, in one 4 s recording -- moves each one-step residual by far less than the
measurement noise on both ends of the step, so its BIC gain stays under ``BIC_MIN``; but it
adds up along an open-loop prediction (the simulation error, MATLAB's ``compare``), where the
noise does not. When the selection stops with structure left in the residual, the best
candidates of its last round that fit it (a positive BIC gain, on a flagged coordinate) are
refined and simulated. One is taken when it

- cuts the multi-step prediction error of the training recordings by ``MULTISTEP_GAIN_MIN``,
- cuts that of the held-out recordings by ``HELDOUT_GAIN_MIN`` -- less, with structure left,
  is what the stand-in rule of :func:`pirem.diagnose.core._one_to_leave_out` drops --,
- and leaves no structure on its coordinate (:func:`pirem.diagnose.residuals.analysis` and the
  smooth-residual test): a mismatch outside the vocabulary (a periodic torque, a cogging force)
  keeps its structure under any named stand-in.

Of those that pass, the one with the lowest training error is taken. Its size is then fitted
to the training recordings' multi-step prediction (:func:`refit`, output error): the one-step
fit of an effect this weak is as uncertain as its evidence (a pole's friction of 0.0227 N m
came out 0.0158 [0.0120, 0.0202] one-step, 0.023 on the multi-step error)."""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.optimize import least_squares

from pirem import effects as fx
from pirem.diagnose import residuals, screen
from pirem.diagnose.criteria import HELDOUT_GAIN_MIN, HORIZON_S, MULTISTEP_CANDIDATES, MULTISTEP_GAIN_MIN
from pirem.diagnose.heldout import multistep_error, segment_residuals, segments
from pirem.diagnose.problem import one_step_residual, robust_sigma, with_effect_vector
from pirem.diagnose.refine import packed, refine, standard_intervals
from pirem.diagnose.selection import Design, Spec, fitted, one_round
from pirem.diagnose.uncertainty import mismatch_windows, smooth_mismatch


class Structure(NamedTuple):
    """What the corrected one-step velocity residual ``resid_vel`` keeps: the residual analysis
    (:func:`pirem.diagnose.residuals.analysis`) and what it flags, the coordinates whose residual
    is smooth in time (:func:`pirem.diagnose.uncertainty.smooth_mismatch`), and the windows beyond
    the noise (:func:`pirem.diagnose.uncertainty.mismatch_windows`)."""

    analysis: dict
    flagged: list
    smooth: list
    windows: list

    @classmethod
    def of(cls, prob, tr, effs, resid_vel, names) -> "Structure":
        res = residuals.analysis(prob, tr, resid_vel, screen.saturated_after(prob, tr, effs))
        return cls(res, residuals.unexplained(prob, res), smooth_mismatch(prob, tr, resid_vel),
                   mismatch_windows(prob, tr, resid_vel, robust_sigma(resid_vel), names))

    def coordinates(self) -> set[str]:
        """The position coordinates where any of the three finds structure or mismatch."""
        return {u["coordinate"] for u in [*self.flagged, *self.smooth, *self.windows]}


def structured_coordinates(prob, tr, effs, names) -> set[str]:
    """The position coordinates where the effects ``effs`` leave structure (:class:`Structure`;
    ``names``: the recordings')."""
    resid_vel = one_step_residual(prob, tr, effs)[:, prob.vel_idx] if effs else tr.r[:, prob.vel_idx]
    return Structure.of(prob, tr, effs, resid_vel, names).coordinates()


def weak_candidate(design: Design, specs: list[Spec], effs, train, test, flagged, taken=frozenset(),
                   log=None) -> tuple[Spec, dict] | None:
    """The candidate the multi-step evidence accepts beside ``specs`` (refined: ``effs``), with its
    evidence for the report, or None. The pool: the candidates on the ``flagged`` coordinates
    (structure left) but the ``taken`` keys (accepted, excluded), fitted one step beside
    ``specs``, with a positive BIC gain, the best ``MULTISTEP_CANDIDATES`` of them. Where the
    held-out recordings are the training ones there is no held-out evidence, and no candidate."""
    prob, tr = design.prob, design.tr
    if not flagged or (len(test) == len(train) and all(a is b for a, b in zip(train, test))):
        return None   # (no recordings held out, as after a training run's first rollout: nothing to confirm it)
    rss0 = design.fit([])[1]
    results, _ = one_round(design, specs, 0, rss0, only=lambda c: c.key not in taken
                           and prob.model.position_of(c.joint) in flagged)
    pool = sorted((r for r in results if r[0] > 0), key=lambda r: -r[0])
    train_before, test_before = multistep_error(prob, train, effs), multistep_error(prob, test, effs)
    best = None
    for gain, share, spec, *_ in pool[:MULTISTEP_CANDIDATES]:
        coordinate = prob.model.position_of(spec.joint)
        trial = refine(prob, tr, fitted(design, specs + [spec]), design.w, design.stuck, design.pos_noise)[0]
        trial = refit(prob, train, trial, [len(trial) - 1])[0]
        train_after, test_after = multistep_error(prob, train, trial), multistep_error(prob, test, trial)
        left = coordinate in structured_coordinates(prob, tr, trial, [r.name for r in train])
        ok = (train_after <= (1.0 - MULTISTEP_GAIN_MIN) * train_before
              and test_after <= (1.0 - HELDOUT_GAIN_MIN) * test_before and not left)
        if log:
            log(f"  multi-step evidence for {spec.label} (BIC gain {gain:.1f}): training "
                f"{train_before:.4g} -> {train_after:.4g}, held-out {test_before:.4g} -> {test_after:.4g}, "
                f"structure {'left' if left else 'gone'} on {coordinate}: {'taken' if ok else 'not taken'}")
        if ok and (best is None or train_after < best[1]["multi_step"]["train_after"]):
            best = (spec, {"bic_gain": float(gain), "share_explained": float(share),
                           "multi_step": {"train_before": train_before, "train_after": train_after,
                                          "heldout_before": test_before, "heldout_after": test_after}})
    return best


def refit(prob, train, effs, ks: list[int]) -> tuple[list, list[dict]]:
    """The effects ``ks`` of ``effs`` with their coefficients fitted to the training recordings'
    open-loop segments (:func:`pirem.diagnose.heldout.segment_residuals`; least squares within
    the physical bounds, the others and every shape parameter held), and for every effect the 95 %
    intervals of that fit ({} for the others). The covariance is a sandwich over the segments,
    each with its neighbour in the same recording (they share half their samples): the errors
    along a segment are correlated, so the squared errors' own scale would be too narrow."""
    if not ks:
        return effs, [{} for _ in effs]
    errors = segment_residuals(prob, train, effs)
    vec0, lb = packed(effs)
    starts = np.cumsum([0] + [fx.n_coef(e.kind) for e in effs])
    free = np.concatenate([np.arange(starts[k], starts[k + 1]) for k in ks])

    def full(theta):
        v = vec0.copy()
        v[free] = theta
        return v

    x0 = np.maximum(vec0[free], lb[free])
    sol = least_squares(lambda th: errors(full(th)).ravel(), x0, bounds=(lb[free], np.inf), x_scale="jac",
                        max_nfev=40 * len(free))
    out = with_effect_vector(effs, full(sol.x))
    segs = segments(train, HORIZON_S)       # the segments' order and count, as segment_residuals has them
    n_seg = len(segs)
    J = sol.jac.reshape(n_seg, -1, len(free))
    score = np.einsum("gnp,gn->gp", J, sol.fun.reshape(n_seg, -1))   # each segment's share of the gradient
    meat = score.T @ score
    same = np.array([a[0] == b[0] for a, b in zip(segs[:-1], segs[1:])], dtype=bool)
    pair = score[:-1][same].T @ score[1:][same]                     # each with its overlapping neighbour
    meat += pair + pair.T
    w, V = np.linalg.eigh(meat)
    meat = (V * np.maximum(w, 0.0)) @ V.T
    bread = np.linalg.pinv(np.einsum("gnp,gnq->pq", J, J))
    cov = np.zeros((vec0.size, vec0.size))
    cov[np.ix_(free, free)] = bread @ meat @ bread * n_seg / max(n_seg - 1, 1)
    ivs = standard_intervals(out, cov)
    return out, [ivs[k] if k in ks else {} for k in range(len(effs))]
