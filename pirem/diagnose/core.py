"""The whole diagnosis: select, refine, bound and score the effects; a :class:`Diagnosis`."""
from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pirem import effects as fx, gp
from pirem.diagnose import equivalent, multistep, screen
from pirem.diagnose.criteria import (
    BIC_MIN,
    EXCITED_CHI2,
    HELDOUT_GAIN_MIN,
    HORIZON_S,
    MAX_EFFECTS,
    MIN_SAMPLES,
    PARAM_FLOORS,
    SHARE_MIN,
    SMOOTH_RATIO_MAX,
    UNDETERMINED_NEAR,
    WINDOW,
    Z2_MIN,
)
from pirem.diagnose.heldout import corrected_error, multistep_error, residual_gp, segment_errors
from pirem.diagnose.problem import (
    Problem,
    Transitions,
    one_step_residual,
    robust_sigma,
    still_joints,
    transitions,
)
from pirem.diagnose.refine import (
    profile_intervals,
    refine,
    standard_intervals,
    union_intervals,
)
from pirem.diagnose.selection import Design, Spec, fitted, plausible, select
from pirem.diagnose.uncertainty import (
    bootstrap,
    exact_evidence,
    mismatch_windows,
)
from pirem.errors import UserError

# --- the whole diagnosis ---------------------------------------------------------------------

class Diagnosis(NamedTuple):
    """What :func:`diagnose` found: ``report`` (report.json's contents, JSON-ready) and what the
    figures draw from: the training transitions, the least-squares design, the refined effects,
    the noise level sigma (per joint's velocity) and the corrected model's velocity residual."""

    report: dict
    transitions: Transitions
    design: Design
    effects: list
    sigma: np.ndarray
    resid_vel: np.ndarray


def entry_key(e: dict) -> tuple:
    """What tells a report's effect entry apart: kind, joint, side, actuator, constant (:attr:`Spec.key`)."""
    return (e["effect"], e["joint"], e["params"].get("side"), e.get("actuator"),
            e["params"].get("name") if fx.kind(e["effect"]).constant else None)


def diagnose(prob: Problem, train, test, seed: int = 0, log=print, with_gp: bool = True,
             exclude=frozenset(), rejected=(), started: float | None = None, forced=()) -> Diagnosis:
    """Steps 1-5 of the method (:mod:`pirem.diagnose`) on training and held-out recordings.
    ``exclude``: keys (:func:`entry_key`) of effects the selection found but that are to be left
    out of the refinement, the intervals and the report (a backward elimination refits without
    them: here, when the corrected model does not predict the held-out recordings better than
    the approximate one; in :func:`pirem.discovery.discover`, by its acceptance rules);
    ``rejected``: why, for the report; ``started``: the perf_counter time the first pass began;
    ``forced``: (spec, evidence) pairs the multi-step evidence took (:mod:`pirem.diagnose.multistep`)."""
    t0 = time.perf_counter() if started is None else started
    if started is None:
        check_lengths(train, test)
        prob = dataclasses.replace(prob, still=still_joints(prob, train))
        if len(prob.still) == len(prob.joints):
            raise UserError(f"--train: no joint moves in the training recordings ({', '.join(prob.joints)} stay "
                            f"within their noise); excite the system")
    names = [r.name for r in train]
    tr, excluded = screen.usable(prob, transitions(prob, train), names)
    sigma0 = robust_sigma(tr.r[:, prob.vel_idx])
    design = Design(prob, tr, sigma0)
    log(f"{len(train)} training recordings, {len(tr.t)} transitions; {len(test)} test recordings")
    for key, ex in excluded.items():
        log(f"  left out of the fit: {ex['transitions']} of {ex['of']} transitions at {key.replace(':', ' ')}")
    specs, tried, evidence, rss0 = select(design, log=log)
    kept = [(sp, ev) for sp, ev in [*zip(specs, evidence), *forced] if sp.key not in exclude]
    specs, evidence = [sp for sp, _ in kept], [ev for _, ev in kept]
    effs_linear = fitted(design, specs)
    effs, cov, kappa, start = refined(prob, tr, effs_linear, design, test)
    weak = [k for k, ev in enumerate(evidence) if "multi_step" in ev]   # sized on the multi-step error
    effs, weak_intervals = multistep.refit(prob, train, effs, weak)
    specs = [Spec.of(e) for e in effs]
    # Noise level: the corrected model's one-step residual (robust).
    resid_vel = one_step_residual(prob, tr, effs)[:, prob.vel_idx] if effs else tr.r[:, prob.vel_idx]
    sigma = robust_sigma(resid_vel)
    windows = mismatch_windows(prob, tr, tr.r[:, prob.vel_idx], sigma, names)
    # 95 % intervals (:func:`_intervals`)
    boot = bootstrap(prob, tr, sigma0, [Spec.of(e) for e in effs_linear],
                     len(train), np.random.default_rng(seed))
    std = [union_intervals(a, b, {}) for a, b in zip(standard_intervals(effs, cov), weak_intervals)]
    intervals = _intervals(design, specs, effs_linear, effs, boot, std, kappa)
    effects_out = _entries(prob, design, specs, effs, intervals, evidence, len(train))
    t_fit = time.perf_counter() - t0
    fit = _heldout_fit(prob, tr, effs, test, False)
    left = multistep.Structure.of(prob, tr, effs, resid_vel, names)    # what the effects leave
    nxt = _next_pass(design, train, test, specs, effs, effects_out, fit, left, (exclude, rejected, forced), log)
    if nxt is not None:
        exclude, rejected, forced = nxt
        return diagnose(prob, train, test, seed, log, with_gp, exclude, rejected, t0, forced)
    if with_gp:
        fit = _heldout_fit(prob, tr, effs, test, with_gp)
    fit["improvement"] = fit["before"] / max(fit["after"], 1e-12)
    unexplained = []
    if left.windows:
        unexplained = [{"windows": left.windows[:20], "n_windows": len(left.windows),
                        "model": "residual GP (no named effect fits these)"}]
    flagged = {u["coordinate"] for u in left.flagged}
    unexplained += left.flagged + [u for u in left.smooth if u["coordinate"] not in flagged]
    report = {
        "approx": prob.model.name, "approx_source": prob.source, "approx_params": prob.params,
        "train": names, "test": [r.name for r in test], "n_transitions": int(len(tr.t)),
        "one_step_residual_sigma": {prob.model.velocity_of(j): float(s) for j, s in zip(prob.joints, sigma)},
        "effects": effects_out,
        "mismatch": windows[:50], "n_mismatch_windows": len(windows),
        "excluded": excluded,
        "still_joints": sorted(prob.still),
        "columns": _columns(train, test),
        "unexplained": unexplained,
        "residual_analysis": left.analysis,
        "fit": fit,
        "rejected": list(rejected),
        "refinement_start": start,
        "candidates": sorted(tried, key=lambda c: (c["round"], -c["bic_gain"])),
        "criteria": {"bic_min": BIC_MIN, "share_min": SHARE_MIN, "window_samples": WINDOW, "z2_min": Z2_MIN,
                     "smooth_ratio_max": SMOOTH_RATIO_MAX},
        "seconds": {"fit": t_fit, "total": time.perf_counter() - t0},
    }
    return Diagnosis(report, tr, design, effs, sigma, resid_vel)


def _next_pass(design: Design, train, test, specs, effs, entries, fit, left: multistep.Structure, state, log):
    """What the next pass of :func:`diagnose` changes, as its (exclude, rejected, forced), or None
    when this pass's effects stand: an effect to leave out (:func:`_one_to_leave_out`), else one to
    take on multi-step evidence (:func:`pirem.diagnose.multistep.weak_candidate`) where structure
    is left, else an alternative the held-out recordings prefer (:func:`_add_alternatives`, which
    also lists the equivalent ones under each entry)."""
    prob = design.prob
    exclude, rejected, forced = state
    out = _one_to_leave_out(prob, test, effs, entries, fit, {u["coordinate"] for u in left.flagged})
    if out is not None:
        k, why = out
        log(f"  left out: {specs[k].label} ({why['why']})")
        return exclude | {entry_key(entries[k])}, (*rejected, why), forced
    weak = None if len(specs) >= MAX_EFFECTS else multistep.weak_candidate(
        design, specs, effs, train, test, left.coordinates(), {s.key for s in specs} | exclude, log)
    if weak is not None:
        return exclude, rejected, (*forced, weak)
    swap = _add_alternatives(design, specs, effs, test, entries, exclude, log)
    if swap is not None:
        k, spec, why, ev = swap
        log(f"  swapped: {specs[k].label} for {spec.label} ({why['why']})")
        return exclude | {entry_key(entries[k])}, (*rejected, why), (*forced, (spec, ev))
    return None


def refined(prob: Problem, tr, effs_linear, design: Design, test) -> tuple:
    """:func:`refine` from the measured states and, where position-dependent laws are among the
    effects, from the velocity-smoothed positions too; the fit whose corrected model predicts the
    held-out recordings better stays. Smoothing removes the positions' noise from the regressors
    (a barely excited stop: 5 of 12 draws within the suite's tolerances from measured starts, 12
    of 12 from smoothed ones) but leaves the increments' own errors, correlated along the motion,
    which bias a fit that the noise did not (arm2's forearm mass +0.12 %, a servo's friction
    +9 %, seed 4800); the held-out recordings told the better one apart on every draw looked at.
    Returns (effects, covariance, long-run factor, which start: "measured" or "smoothed")."""
    plain = refine(prob, tr, effs_linear, design.w, design.stuck, design.pos_noise)
    # a law of the position (a spring, a stop; a model constant, through gravity and inertia)
    of_position = any(fx.kind(e.kind).variable == "q" or fx.kind(e.kind).constant for e in effs_linear)
    if tr.x0_smooth is None or not of_position:
        return (*plain, "measured")
    smooth = refine(prob, tr, effs_linear, design.w, design.stuck, design.pos_noise, smoothed=True)
    if corrected_error(prob, test, smooth[0]) < corrected_error(prob, test, plain[0]):
        return (*smooth, "smoothed")
    return (*plain, "measured")


def _add_alternatives(design: Design, specs, effs, test, entries, exclude=frozenset(), log=None):
    """Equivalent explanations (:mod:`pirem.diagnose.equivalent`) under each effect's entry; the
    first one that predicts the held-out recordings better beyond their noise (and was not left
    out before), as (index of the effect it replaces, its spec, why, its evidence), or None."""
    if not effs:
        return None
    after = segment_errors(design.prob, test, effs)
    best = equivalent.linear_best(design, specs)   # once: the same for every effect's replacements
    for k, entry in enumerate(entries):
        alts = equivalent.alternatives(design, best, effs, test, after, k)
        if not alts:
            continue
        entry["alternatives"] = [a for a, _ in alts]
        if log:
            log(f"  equivalent to {specs[k].label}: " + ", ".join(f"{a['effect']} on {a['joint']}" for a, _ in alts))
        better = sorted((a for a in alts if a[0]["heldout_better"] and a[1].key not in exclude),
                        key=lambda a: a[0]["heldout_after"])
        if better:
            alt, spec = better[0]
            why = {"effect": entry["effect"], "joint": entry["joint"],
                   "why": f"{spec.label} explains the training data as well (BIC {alt['bic_gap']:.1f} apart) and "
                          f"predicts the held-out recordings better beyond their noise ({alt['heldout_after']:.4g} "
                          f"against {after.mean() ** 0.5:.4g})"}
            ev = {"bic_gain": float(entry["evidence"]["bic_gain"] - alt["bic_gap"]),
                  "share_explained": float(entry["evidence"]["share_explained"]),
                  "replaces": {"effect": entry["effect"], "joint": entry["joint"]}}
            return k, spec, why, ev
    return None


def _columns(train, test) -> dict:
    """The recordings' columns the diagnosis ignored (extra) and filled (missing: a still joint's)."""
    recs = list(train) + list(test)
    return {"ignored": sorted({c for r in recs for c in r.extra}),
            "filled": sorted({c for r in recs for c in r.missing})}


def check_lengths(train, test) -> None:
    """UserError (one line) unless every recording has MIN_SAMPLES samples and there is a test one."""
    for what, recs in (("training", train), ("test", test)):
        if not recs:
            raise UserError(f"no {what} recordings; pass a directory with at least one")
        for r in recs:
            if len(r.t) < MIN_SAMPLES:
                raise UserError(f"{r.name}: {len(r.t)} samples; the diagnosis needs at least {MIN_SAMPLES} per "
                                f"recording (its mismatch windows average {WINDOW}, its spring search takes the 20 "
                                f"most extreme): record longer")


def _entries(prob: Problem, design: Design, specs, effs, intervals, evidence, n_train) -> list[dict]:
    """report.json's effect entries, each with its drop-one BIC gain against the others."""
    effects_out = []
    drops, excited = exact_evidence(design, effs, n_train)
    for k, (s, e) in enumerate(zip(specs, effs)):
        effects_out.append({
            "effect": e.kind, "coordinate": prob.model.position_of(e.joint), "joint": e.joint,
            **({"actuator": e.actuator} if fx.kind(e.kind).actuator else {}),
            "params": fx.params(e), "units": _units(prob, e),
            "interval_95": {key: iv for key, iv in intervals[k].items() if key != "nominal"},
            **_at_bound(e),
            **(identifiable(design, s) if fx.kind(e.kind).constant else {}),
            "excited_trajectories": excited[k],
            "of_trajectories": n_train,
            "evidence": {**evidence[k], "bic_gain_drop_one": drops[k]},
            "mjcf": fx.mjcf(e, prob.damping(e.joint), prob.actuator(e.actuator) if fx.kind(e.kind).actuator else None),
        })
    return effects_out


def _at_bound(e) -> dict:
    """``at_bound``: the parameters whose estimate sits at its physical bound (0 for a stiffness,
    a damping, a friction, a delay, a mass or armature; a gain's 0): the data push past it, so the
    estimate is the bound, not a measurement."""
    floors = set(PARAM_FLOORS) | set(fx.kind(e.kind).floors)
    at = [key for key, v in fx.params(e).items()
          if key in floors and not isinstance(v, str) and abs(v) <= 1e-9 * max(1.0, abs(e.nominal or 0.0))]
    return {"at_bound": at} if at else {}


def _units(prob: Problem, e) -> dict:
    """An effect's parameters' units: a joint effect's in the joint's force and position units,
    a command-path effect's in its actuator's input unit (a servo's target: rad)."""
    if fx.kind(e.kind).actuator:
        return fx.kind(e.kind).units(prob.control_unit(e.actuator), "rad", e.param)
    return fx.units(e.kind, prob.is_slide(e.joint), e.param)


def _one_to_leave_out(prob: Problem, test, effs, entries, fit, structured=frozenset()) -> tuple[int, dict] | None:
    """An effect that should not stay, and why: one that the others, refined, make redundant
    (drop-one BIC gain <= 0), else, when the corrected model predicts the held-out recordings
    worse than the approximate one -- or hardly better (by less than ``HELDOUT_GAIN_MIN``) while
    the residual analysis still finds structure on its coordinate (``structured``: the effects
    stand in for a mismatch outside the vocabulary) -- the effect whose removal helps them
    most -- unless the held-out error is at least ``HELDOUT_GAIN_MIN`` / 2 below the
    approximate model's and even that effect carries over half of the gain (its removal undoes
    it): the held-out recordings then show that physics, which is no stand-in. (Equal errors
    with a white residual keep the effects: the held-out recordings do not excite them, e.g. a
    spring they never reach.) An effect whose
    size the data do not determine (:func:`undetermined`) goes when the held-out error is within
    ``UNDETERMINED_NEAR`` of the same without it."""
    dt = float(np.median(np.concatenate([np.diff(r.t) for r in test])))
    for k, e in enumerate(effs):   # refined to what is not the physics it names (a delay of no time)
        if not plausible(Spec.of(e), e.coef, dt):
            return k, {"effect": entries[k]["effect"], "joint": entries[k]["joint"],
                       "why": "its refined estimate is implausible (a delay under 5 % of a sample, or a dead "
                              "band's fraction outside 0.5-1.5)"}
    for k, en in enumerate(entries):   # refined to almost nothing: no recording tells it from its absence
        if en["excited_trajectories"] == 0 and "multi_step" not in en["evidence"]:
            return k, {"effect": en["effect"], "joint": en["joint"],
                       "why": f"its refined estimate improves no training recording's fit by more than "
                              f"chi^2 {EXCITED_CHI2:g}"}
    for k, en in enumerate(entries):   # the size not determined, and the held-out recordings no worse without it
        why = undetermined(en)
        if why is not None:
            without = corrected_error(prob, test, effs[:k] + effs[k + 1:])
            if without <= (1.0 + UNDETERMINED_NEAR) * fit["after"]:
                return k, {"effect": en["effect"], "joint": en["joint"],
                           "why": f"{why}, and the held-out error without it is {without:.4g} against "
                                  f"{fit['after']:.4g}"}
    # (an effect taken on multi-step evidence has too little one-step evidence for these two rules)
    drops = [np.inf if "multi_step" in e["evidence"] else e["evidence"]["bic_gain_drop_one"] for e in entries]
    if drops and min(drops) <= 0:
        k = int(np.argmin(drops))
        return k, {"effect": entries[k]["effect"], "joint": entries[k]["joint"],
                   "why": f"drop-one BIC gain {drops[k]:.1f} <= 0 after the exact refinement"}
    stand_in = fit["after"] > (1.0 - HELDOUT_GAIN_MIN) * fit["before"] and any(
        e["coordinate"] in structured for e in entries)
    if effs and (fit["after"] > fit["before"] or stand_in):
        errs = [corrected_error(prob, test, effs[:k] + effs[k + 1:]) for k in range(len(effs))]
        k = int(np.argmin(errs))
        # a stand-in carries little of the held-out gain: where that gain is at least half the
        # stand-in threshold and even this effect carries over half of it (its removal undoes
        # it), it is the physics the held-out recordings show, not a stand-in
        gain = fit["before"] - fit["after"]
        if gain >= 0.5 * HELDOUT_GAIN_MIN * fit["before"] and errs[k] - fit["after"] > 0.5 * gain:
            return None
        why = "is not below" if fit["after"] > fit["before"] else \
            f"is less than {HELDOUT_GAIN_MIN:.0%} below, with structure left in the residual on its coordinate, of"
        return k, {"effect": entries[k]["effect"], "joint": entries[k]["joint"],
                   "why": f"the corrected model's held-out error {fit['after']:.4g} {why} the approximate "
                          f"model's {fit['before']:.4g}; without it {errs[k]:.4g}"}
    return None


def undetermined(entry: dict, near: float = UNDETERMINED_NEAR) -> str | None:
    """Why an effect's size is not determined by the data, or None: its magnitude's 95 %
    interval reaches within ``near`` of the estimate's distance from no effect (0; a gain of 1),
    so the recordings cannot tell it from an effect a tenth its size (e.g. a spring fitted to the
    last few samples of one recording, stiffness 56 [0.85, 111]). A model constant is exempt:
    its interval is about a value, not a presence."""
    kind = fx.kind(entry["effect"])
    key, none = kind.magnitude
    if kind.constant or not key or key not in entry["interval_95"]:
        return None
    lo, hi = entry["interval_95"][key]
    est = entry["params"][key]
    near_end, sign = (lo, 1.0) if est > none else (hi, -1.0)
    if sign * (near_end - none) < near * abs(est - none):    # includes an interval past no effect
        return (f"its {key}'s 95 % interval [{lo:.4g}, {hi:.4g}] reaches within {near:.0%} of no effect ({none:g}) "
                f"from the estimate {est:.4g}: the data do not determine its size")
    return None


def identifiable(design: Design, spec: Spec, min_corr: float = 0.99) -> dict:
    """A wrong constant the data cannot tell apart from others: every model constant whose change
    moves the recorded velocities the same way (|correlation| of the whitened columns >= 0.99)
    forms its group; the report names the group and fits the one constant (``spec``)."""
    col = design.columns(spec)[:, 0]
    group = [spec.param]
    for name, value in design.prob.constants.items():
        if name == spec.param:
            continue
        other = design.columns(Spec(fx.PARAMETER, spec.joint, param=name, nominal=value))[:, 0]
        den = np.linalg.norm(col) * np.linalg.norm(other)
        if den > 0 and abs(col @ other) / den >= min_corr:
            group.append(name)
    if len(group) == 1:
        return {"identifiable_group": group}
    return {"identifiable_group": group,
            "note": f"only a combination of {', '.join(group)} is identifiable from these recordings; "
                    f"{spec.param} alone explains them"}


def _intervals(design: Design, specs, effs_linear, effs, boot, std, kappa) -> list[dict]:
    """95 % intervals: the union of the bootstrap over trajectories (shifted from the linear to the
    refined estimate), the delta-method interval of the exact fit (autocorrelation-corrected) and,
    for a unilateral spring, the profile-likelihood interval over its position."""
    intervals = []
    for k, (el, e) in enumerate(zip(effs_linear, effs)):
        lin, ref = fx.params(el), fx.params(e)
        shift = {key: ref[key] - lin[key] for key in ref if not isinstance(ref[key], str)}
        iv = union_intervals(boot[k], std[k], shift)
        if fx.kind(e.kind).nl == "position":
            iv = union_intervals(iv, profile_intervals(design, specs, k, kappa), {})
        for key in iv:      # physical bounds (a stiffness or a friction force is not negative)
            if key in PARAM_FLOORS or key in fx.kind(e.kind).floors:
                iv[key][0] = max(iv[key][0], 0.0)
        intervals.append(iv)
    return intervals


def _heldout_fit(prob: Problem, tr: Transitions, effs, test, with_gp: bool) -> dict:
    """Step 5: the normalized multi-step error on the test recordings of the approximate model,
    the corrected one and (``with_gp``) the approximate model plus a residual GP."""
    fit = {"metric": f"normalized multi-step prediction RMSE: open-loop predictions over {HORIZON_S:g} s "
                     f"segments of the test recordings under their recorded controls, error / std of each "
                     f"state coordinate in the test data, RMS over segments, steps and coordinates",
           "before": corrected_error(prob, test), "after": corrected_error(prob, test, effs)}
    if with_gp:
        post = residual_gp(tr)

        def gp_mean(x, u):
            return jax.vmap(lambda x_, u_: gp.predict(post, jnp.concatenate([x_, jnp.ravel(u_)]))[0])(
                jnp.asarray(x), jnp.asarray(u))

        fit["residual_gp"] = multistep_error(prob, test, add=gp_mean)
    return fit
