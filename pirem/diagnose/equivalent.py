"""Equivalent explanations: another effect that explains the training data and predicts the
held-out data as well as an accepted one, reported beside it with what would tell them apart.

For each accepted effect, every other hypothesis is fitted in its place (the rest kept); those
within ``BIC_CLOSE`` of the accepted set's information criterion on the training data, or
within ``BIC_SHARE`` of what the effect itself gains, are scored on the held-out recordings.
One whose held-out error differs from the corrected model's by less than the held-out noise --
twice the standard error of the paired difference over segments, or 2 % -- is an equivalent
explanation: the recordings cannot separate them, so the report names both instead of picking
one by a small BIC margin. One that predicts the held-out data better by more than that is
the finding instead (``heldout_better``; :func:`pirem.diagnose.core.diagnose` swaps it in and
lists the other): close on the training data, preferred by the data it was not fitted to (a
closed-loop command carries the measurement noise of the state it was computed from, which can
favour an actuator's gain over the joint's damping by a few BIC; one 4 s recording can favour
a pole's damping over its dry friction).
"""
from __future__ import annotations

import numpy as np

from pirem import effects as fx
from pirem.diagnose.heldout import segment_errors
from pirem.diagnose.selection import Design, Spec, best_nl, candidates, n_params, plausible

BIC_CLOSE = 10.0     # a replacement this close on the training data (or within BIC_SHARE of the
BIC_SHARE = 0.05     # effect's own gain) is scored on the held-out data, which decides
MAX_SCORED = 3       # at most this many replacements per effect are scored
REL_CLOSE = 0.02     # held-out errors within 2 % (or two standard errors) are the same

_SIGNAL = {"q": "position", "qd": "velocity", "u": "command"}


def signal(spec: Spec) -> str:
    """What a hypothesis's force follows: the joint's position, velocity, the command, nothing
    (a constant force), or (a model constant) its acceleration and gravity load."""
    if fx.kind(spec.kind).constant:
        return "acceleration (inertia) and gravity load"
    if fx.kind(spec.kind).uniform:
        return "nothing (it is constant)"
    return _SIGNAL[fx.kind(spec.kind).variable]


def separate_by(a: Spec, b: Spec) -> str:
    """What recording would tell two equivalent explanations apart."""
    sa, sb = signal(a), signal(b)
    where = a.joint if a.joint == b.joint else f"{a.joint} and {b.joint}"
    if sa == sb:
        return (f"both follow the {sa} of {where}: a recording over a wider range of it (larger and smaller "
                f"amplitudes, both signs) separates them")

    def follows(x: Spec, s: str) -> str:
        return "is constant" if fx.kind(x.kind).uniform else f"follows the {s} of {x.joint}"

    return (f"{a.label} {follows(a, sa)}, {b.label} {follows(b, sb)}: excite {where} so that "
            f"those vary independently (steps of several sizes held to steady motion, and fast reversals; or a "
            f"sine sweep from 0.1 to 5 Hz at two amplitudes)")


def alternatives(design: Design, specs: list[Spec], effs, test, after_segments: np.ndarray,
                 k: int) -> list[tuple[dict, Spec]]:
    """The equivalent replacements of accepted effect k (:mod:`pirem.diagnose.equivalent`), each
    as its report entry and its spec; ``specs``: the accepted ones as :func:`linear_best` fits them."""
    prob = design.prob
    others = specs[:k] + specs[k + 1:]
    _, rss = design.fit(specs)
    bic0 = design.bic(rss, n_params(specs))
    own = design.bic(design.fit(others)[1], n_params(others)) - bic0   # what effect k itself gains
    taken = {s.key for s in specs}
    close = []
    for cand in candidates(prob):
        if cand.key in taken:
            continue
        if cand.nl is not None:
            cand = cand._replace(nl=best_nl(design, others, cand))
        trial = others[:k] + [cand] + others[k:]
        coefs, rss_c = design.fit(trial)
        empty = fx.n_coef(cand.kind) and not np.any(coefs[k])   # fitted to nothing: no explanation
        if empty or not plausible(cand, coefs[k], float(np.median(design.tr.dt))):
            continue
        gap = design.bic(rss_c, n_params(trial)) - bic0
        if gap <= max(BIC_CLOSE, BIC_SHARE * own):
            close.append((gap, cand, cand.effect(coefs[k])))
    out = []
    for gap, cand, e in sorted(close, key=lambda c: c[0])[:MAX_SCORED]:
        alt = segment_errors(prob, test, effs[:k] + [e] + effs[k + 1:])
        # a paired comparison of the segments' mean squared errors: within two standard errors
        # of their difference, or 2 % in RMSE (4 % in mean square), they are the same
        d = alt - after_segments
        se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else 0.0
        err, err_alt = float(np.sqrt(after_segments.mean())), float(np.sqrt(alt.mean()))
        noise = max(2.0 * REL_CLOSE * err ** 2, 2.0 * se)
        if abs(float(d.mean())) <= noise or float(d.mean()) < -noise:
            out.append(({"effect": cand.kind, "joint": cand.joint, "coordinate": prob.model.position_of(cand.joint),
                         **({"actuator": cand.actuator} if fx.kind(cand.kind).actuator else {}),
                         "params": fx.params(e), "bic_gap": float(gap), "heldout_after": err_alt,
                         "heldout_better": bool(float(d.mean()) < -noise),
                         "separate_by": separate_by(specs[k], cand)}, cand))
    return out


def linear_best(design: Design, specs: list[Spec]) -> list[Spec]:
    """The accepted specs with each nonlinear parameter (a delay, a spring's position) at its
    best in the linear design when that fits it better than the refined value: the design is
    linearized at the approximate model, and a refined 22 ms servo latency can fit it 10x worse
    than its own optimum, which would make every replacement look close."""
    out = list(specs)
    for i, s in enumerate(specs):
        if s.nl is None:
            continue
        trial = out[:i] + [s._replace(nl=best_nl(design, out[:i] + out[i + 1:], s))] + out[i + 1:]
        if design.fit(trial)[1] < design.fit(out)[1]:
            out = trial
    return out
