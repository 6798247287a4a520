"""Discovery inside Algorithm 1: after a failed real rollout, diagnose every real rollout so far
against the current approximate model, and keep only the effects the data carries.

The diagnosis is :mod:`pirem.diagnose` on the measured states and recorded controls of the
real rollouts (one recording each, at the control period). With two or more rollouts the
newest is held out of the fit and scores it; with one, the fit and the score use the same
rollout. An effect the diagnosis reports is accepted only if

1. it survives the drop-one BIC test against the other reported effects (gain > 0),
2. its 95 % interval of its magnitude excludes no effect (0; a gain of 1; a constant's nominal value),
   and a law placed on its joint (a spring's rest position) is placed by the data: that
   parameter's 95 % interval is at most ``LOCATION_SPAN_MAX`` times as wide as the range of
   positions the fitted rollouts covered on the joint (a force the rollouts saw only locally, an
   elastic cable's pull about a reach, fits a joint spring whose rest position the data leave
   tens of radians wide; re-plans that draw it from that interval plan for forces no arm meets),
3. it is excited in at least one of the fitted rollouts,
4. with a single rollout, it is the strongest (drop-one BIC gain) on its joint (at most one
   effect per joint), and
Rules 1-4 run as a backward elimination (:func:`eliminate`): the failing effect with the
smallest drop-one gain is left out and the rest refitted and judged again, until all pass.

5. the accepted set predicts the scoring rollout (open loop under its recorded controls, 1 s
   segments) better than the current model without it.

A diagnosis that fails numerically (too few samples, a singular fit) accepts nothing and says
why; it never ends the run. The accepted effects correct the plant's approximate model
(:func:`corrected_plant`); :mod:`pirem.replan` re-plans pi^a on it.
"""
from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import numpy as np

from pirem import effects as fx, plant as plants, recordings, runs
from pirem.diagnose import Problem, diagnose
from pirem.diagnose.core import entry_key as _key
from pirem.diagnose.heldout import corrected_error
from pirem.diagnose.problem import with_constants
from pirem.errors import UserError

MIN_TRANSITIONS = 20   # fewer transitions to fit than this: no diagnosis
LOCATION_SPAN_MAX = 2.0   # a rest position placed within this many times the covered range of positions


class Finding(NamedTuple):
    """What one diagnosis inside a run found: ``accepted`` (report.json effect entries),
    ``rejected`` ({effect, joint, why}), the held-out errors of the current and the corrected
    model, the seconds it took, and ``error`` (why the diagnosis could not run, or None)."""

    accepted: list
    rejected: list
    error_before: float | None
    error_after: float | None
    seconds: float
    error: str | None = None

    def as_json(self) -> dict:
        return self._asdict()


def recording(traj: plants.Trajectory, name: str) -> recordings.Recording:
    """A real rollout as a diagnosis recording: t, the measured states, u per row (the last unused):
    (T,) for one actuator, (T, n_u) for several (:meth:`pirem.diagnose.Problem.controls`)."""
    u = np.vstack([traj.u, np.zeros((1, traj.u.shape[1]))])
    return recordings.Recording(name, np.asarray(traj.t), np.asarray(traj.x_meas), u[:, 0] if u.shape[1] == 1 else u)


def _why_not(e: dict, strongest: dict, single: bool, kinds=None, spans=None) -> str | None:
    """Rules 1-4 of the module docstring for one reported effect (and, for an MJCF model, that
    its kind is one of ``kinds``, those the model's arrays can hold); ``spans``: per joint, the
    range of positions the fitted rollouts covered. None if it passes."""
    kind = fx.kind(e["effect"])
    if not kind.in_approx:
        return ("a control delay cannot go into the model pi^a is planned on (it has no control "
                "history); the residual GP learns it")
    if kinds is not None and e["effect"] not in kinds:
        return (f"the MJCF approximate model cannot hold a {e['effect']} (its arrays take "
                f"{', '.join(kinds)}); the residual GP learns it")
    drop = e["evidence"].get("bic_gain_drop_one", e["evidence"].get("bic_gain", 0.0))
    if drop <= 0:
        return f"drop-one BIC gain {drop:.1f} <= 0"
    key, none = ("value", e["params"]["nominal"]) if kind.constant else kind.magnitude
    lo, hi = e["interval_95"].get(key, [-np.inf, np.inf])
    if lo <= none <= hi:
        return f"95 % interval of {key} [{lo:.4g}, {hi:.4g}] includes {none:g}"
    span = (spans or {}).get(e["joint"])
    if kind.location and span and kind.location in e["interval_95"]:
        lo, hi = e["interval_95"][kind.location]
        if not hi - lo <= LOCATION_SPAN_MAX * span:
            return (f"the data do not place it: the 95 % interval of {kind.location} [{lo:.4g}, {hi:.4g}] is more "
                    f"than {LOCATION_SPAN_MAX:g}x the {span:.3g} the fitted rollouts covered on {e['joint']}")
    if e.get("excited_trajectories", 1) < 1:
        return "not excited in any fitted rollout"
    if single and strongest[e["joint"]] is not e:
        return f"a stronger effect on {e['joint']} (one effect per joint from one rollout)"
    return None


def accept(effects: list[dict], n_fitted: int, kinds=None, spans=None) -> tuple[list[dict], list[dict]]:
    """Rules 1-4 over a report's effect entries (``spans``: :func:`_why_not`): (accepted, rejected
    with the reason)."""
    def gain(e):
        return e["evidence"].get("bic_gain_drop_one", e["evidence"].get("bic_gain", 0.0))

    strongest = {}
    for e in effects:
        if e["joint"] not in strongest or gain(e) > gain(strongest[e["joint"]]):
            strongest[e["joint"]] = e
    accepted, rejected = [], []
    for e in effects:
        why = _why_not(e, strongest, n_fitted == 1, kinds, spans)
        if why is None:
            accepted.append(e)
        else:
            rejected.append({"effect": e["effect"], "joint": e["joint"], "why": why, "key": _key(e)})
    return accepted, rejected


def eliminate(prob: Problem, train, test, seed: int) -> tuple[list[dict], list[dict]]:
    """Rules 1-4 as a backward elimination: while the diagnosis reports an effect that fails
    them, leave out the one with the smallest drop-one BIC gain and diagnose again (refinement
    and intervals without it), so that an effect confounded with a spurious one is judged on
    its own. (accepted, every rejection with its reason)."""
    exclude, rejected = set(), []
    q = [np.concatenate([r.x[:, i] for r in train]) for i in prob.pos_idx]
    spans = {j: float(np.ptp(qj)) for j, qj in zip(prob.joints, q)}
    while True:
        rep = diagnose(prob, train, test, seed=seed, log=lambda *a: None, with_gp=False,
                       exclude=frozenset(exclude)).report
        accepted, now = accept(rep["effects"], len(train), None if prob.mj is None else fx.IN_MJMODEL, spans)
        if not now:
            return accepted, rejected
        worst = min((e for e in rep["effects"] if any(_key(e) == r["key"] for r in now)),
                    key=lambda e: e["evidence"].get("bic_gain_drop_one", 0.0))
        rejected += [r for r in now if r["key"] == _key(worst)]
        exclude.add(_key(worst))


def discover(prob: Problem, trajs, seed: int) -> Finding:
    """Diagnose the real rollouts ``trajs`` (oldest first) against ``prob``'s model; rules 1-5."""
    t0 = time.perf_counter()
    recs = [recording(tr, f"rollout_{k + 1:02d}") for k, tr in enumerate(trajs)]
    train, test = (recs[:-1], recs[-1:]) if len(recs) >= 2 else (recs, recs)
    n_fit = sum(len(r.t) - 1 for r in train)
    if n_fit < MIN_TRANSITIONS:
        return Finding([], [], None, None, time.perf_counter() - t0,
                       f"diagnosis skipped: {n_fit} transitions to fit, fewer than {MIN_TRANSITIONS}")
    try:
        accepted, rejected = eliminate(prob, train, test, seed)
        before = corrected_error(prob, test)
        after = corrected_error(prob, test, [fx.from_params(e["effect"], e["joint"], e["params"], e.get("actuator"))
                                             for e in accepted])
    except (UserError, np.linalg.LinAlgError, ValueError, ArithmeticError, IndexError) as err:
        why = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        return Finding([], [], None, None, time.perf_counter() - t0, f"diagnosis failed: {why}")
    rejected = [{k: v for k, v in r.items() if k != "key"} for r in rejected]
    if accepted and not after < before:
        rejected += [{"effect": e["effect"], "joint": e["joint"],
                      "why": f"held-out error {after:.4g} not below {before:.4g} without it"} for e in accepted]
        accepted, after = [], before
    return Finding(accepted, rejected, before, after, time.perf_counter() - t0)


def describe(e: dict) -> str:
    """One effect entry in words: kind on coordinate, values with intervals."""
    vals = []
    for key, v in e["params"].items():
        if isinstance(v, str):
            vals.append(f"{key} {v}")
            continue
        iv = e["interval_95"].get(key)
        unit = e.get("units", {}).get(key, "")
        vals.append(f"{key} {v:.4g} {unit}".rstrip() + (f" [{iv[0]:.4g}, {iv[1]:.4g}]" if iv else ""))
    return f"{e['effect']} on {e['coordinate']}: " + ", ".join(vals)


# --- the approximate model corrected by what discovery accepted ----------------------------

class Accepted(NamedTuple):
    """An effect discovery accepted into the approximate model after rollout ``after_rollout``:
    the fitted :class:`pirem.effects.Effect`, and its report entry (intervals, evidence, units,
    MJCF change) as ``discovery/after_NN.json`` holds it."""

    effect: fx.Effect
    after_rollout: int
    report: dict

    def as_json(self) -> dict:
        return {**self.report, "after_rollout": self.after_rollout}


def accepted_effects(entries: list[dict], n: int) -> tuple[Accepted, ...]:
    """The report entries a diagnosis after rollout n accepted, as :class:`Accepted` effects."""
    return tuple(Accepted(fx.from_params(e["effect"], e["joint"], e["params"], e.get("actuator")), n, e)
                 for e in entries)


def corrected_after(plant: plants.Plant, accepted: tuple[Accepted, ...], n: int) -> plants.Plant:
    """The plant with its approximate model plus the effects accepted after rollout n."""
    return with_effects(plant, [a.effect for a in accepted], f"after{n:02d}", f"corrected after rollout {n}")


def corrected_plant(plant: plants.Plant, entries: list[dict], n: int) -> plants.Plant:
    """:func:`corrected_after` from the report entries (discovery/after_NN.json's 'accepted')."""
    return corrected_after(plant, accepted_effects(entries, n), n)


def with_effects(plant: plants.Plant, effs, tag: str, why: str) -> plants.Plant:
    """The plant with the effects in its approximate model: forces in the analytic model's
    equations and its constants changed, or everything in the derived MjModel's arrays."""
    if plant.derived is not None:
        return dataclasses.replace(plant, derived=fx.corrected_mjmodel(plant.derived, effs),
                                   derived_marks=f"{plant.derived_marks} ({why})")
    forces = [e for e in effs if not fx.kind(e.kind).constant]
    return dataclasses.replace(plant, approx=fx.corrected_model(plant.approx, forces, tag),
                               approx_params=with_constants(plant.approx_params, effs))


def planned_model(plant: plants.Plant, run_dir: str, k: int) -> plants.Plant:
    """The plant with the approximate model rollout k's policy was planned on: f^a plus the effects
    discovery accepted after rollouts 1 .. k-1 of the run in ``run_dir`` (for videos' ghosts)."""
    for n in range(1, k):
        found = runs.load_discovery(run_dir, n)
        if found and found["accepted"]:
            plant = corrected_plant(plant, found["accepted"], n)
    return plant

