"""The diagnosis in pictures, one function per figure; :func:`plots` writes all that apply."""
from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pirem import (
    effects as fx,  # noqa: E402
    recordings,  # noqa: E402
)
from pirem.diagnose.core import Diagnosis  # noqa: E402
from pirem.diagnose.criteria import HORIZON_S  # noqa: E402
from pirem.diagnose.heldout import open_loop  # noqa: E402
from pirem.diagnose.problem import Problem, delayed_input, transitions  # noqa: E402
from pirem.diagnose.selection import Spec  # noqa: E402
from pirem.diagnose.uncertainty import contribution  # noqa: E402


def _save(fig, out: str, name: str) -> str:
    path = os.path.join(out, name)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def residual_over_time(dg: Diagnosis, prob: Problem, train, out: str) -> str:
    """The one-step velocity residual over time / noise, approximate and corrected model, for up to
    four training recordings; mismatch windows shaded."""
    rep, tr, sigma = dg.report, dg.transitions, dg.sigma
    n_show = min(4, len(train))
    nj = len(prob.joints)
    fig, axes = plt.subplots(n_show, nj, figsize=(6 * nj, 2.2 * n_show + 0.6), squeeze=False, sharex=False)
    for i in range(n_show):
        m = tr.traj == i
        for j, joint in enumerate(prob.joints):
            ax = axes[i, j]
            ax.plot(tr.t[m], tr.r[m, prob.vel_idx[j]] / sigma[j], "k", lw=0.7, label="approximate model")
            ax.plot(tr.t[m], dg.resid_vel[m, j] / sigma[j], "C2", lw=0.7, label="corrected model")
            for w in rep["mismatch"]:
                if w["trajectory"] == train[i].name and w["coordinate"] == prob.model.position_of(joint):
                    ax.axvspan(w["t_start"], w["t_end"], color="C3", alpha=0.2, lw=0)
            ax.set_ylabel(f"{train[i].name}\n{prob.model.velocity_of(joint)} residual / sigma", fontsize=7)
            if i == 0:
                ax.legend(fontsize=7, loc="upper right")
            ax.set_xlabel("t [s]")
    fig.suptitle("One-step residual / noise (shaded: mismatch beyond noise)", fontsize=10)
    fig.tight_layout()
    return _save(fig, out, "residual_over_time.png")



def effect_fits(dg: Diagnosis, prob: Problem, out: str) -> str:
    """Per accepted effect: the residual as a generalized force against the effect's variable,
    with the fitted force law."""
    tr, design, effs = dg.transitions, dg.design, dg.effects
    fig, axes = plt.subplots(1, len(effs), figsize=(5.5 * len(effs), 4), squeeze=False)
    for k, e in enumerate(effs):
        ax = axes[0, k]
        j = prob.joints.index(e.joint)
        g = design.sensitivity(Spec.of(e))                            # (n, nv)
        others = [f for f in effs if f is not e]
        rest = design.y - sum((contribution(design, f) for f in others), np.zeros(design.N))
        rest = rest.reshape(-1, len(prob.vel_idx))
        Qhat = (g * rest).sum(1) / np.maximum((g * g).sum(1), 1e-12)   # per-sample force estimate
        kind = fx.kind(e.kind)
        var = kind.variable
        xs = {"q": tr.xm[:, prob.pos_idx[j]], "qd": tr.xm[:, prob.vel_idx[j]],
              "u": prob.actuator_input(tr.u, e.actuator) if var == "u" else None}[var]
        if kind.delayed:   # its variable: the delayed input less the commanded one
            xs = delayed_input(prob, e, tr.u, tr.u_hist, tr.dt)
        if kind.constant:  # its variable: the force the changed constant stands for
            c = contribution(design, e).reshape(-1, len(prob.vel_idx))
            xs = (g * c).sum(1) / np.maximum((g * g).sum(1), 1e-12)
        ax.plot(xs, Qhat, ".", ms=1.5, color="0.5", alpha=0.5, label="residual as a force")
        x_lo, x_hi = np.percentile(xs, [1, 99])
        if kind.nl == "position":   # the spring's location, what lies beyond it, as much before it
            depth = max(xs.max() - e.nl, 0.0) if e.side == "above" else max(e.nl - xs.min(), 0.0)
            width = max(0.5, 2.0 * depth)
            x_lo, x_hi = (e.nl - width, e.nl + depth) if e.side == "above" else (e.nl - depth, e.nl + width)
        x_lo, x_hi = max(x_lo, xs.min()), min(x_hi, xs.max())
        grid = np.linspace(x_lo, x_hi, 400)
        q = grid if var == "q" else np.zeros_like(grid)
        qd = grid if var == "qd" else np.zeros_like(grid)
        u = grid if var == "u" else np.zeros_like(grid)
        law = grid if not kind.force else np.asarray(fx.force(e, q, qd, u, xp=np))
        ax.plot(grid, law, "C3", lw=2, label="fitted")
        name = {"q": prob.model.position_of(e.joint), "qd": prob.model.velocity_of(e.joint),
                "u": var == "u" and f"actuator {e.actuator or 'u'}'s input [{prob.control_unit(e.actuator)}]"}[var]
        if kind.delayed:
            name = f"delayed minus commanded force ({fx.params(e)['delay_s'] * 1e3:.3g} ms late)"
        if kind.constant:
            p = fx.params(e)
            name = f"force of {p['name']} = {p['value']:.4g} instead of {p['nominal']:.4g}"
        ax.set_xlabel(name)
        ax.set_xlim(x_lo, x_hi)
        if kind.actuator:   # a command-path effect: the change of the actuator's input
            ax.set_ylabel(f"change of actuator {e.actuator or 'u'}'s input [{prob.control_unit(e.actuator)}]")
        else:
            ax.set_ylabel(f"generalized force on {e.joint} [{'N' if prob.is_slide(e.joint) else 'N m'}]")
        inside = (xs >= x_lo) & (xs <= x_hi)
        lo, hi = np.percentile(Qhat[inside], [0.5, 99.5])
        pad = 0.2 * (hi - lo + 1e-9)
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_title(f"{e.kind} on {prob.model.position_of(e.joint)}", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, out, "effects.png")



def heldout_prediction(dg: Diagnosis, prob: Problem, test, out: str) -> str:
    """A held-out segment, measured, approximate and corrected: the one where the approximate
    model's one-step residual is largest (the mismatch), from 1 s before it."""
    sigma, effs = dg.sigma, dg.effects
    tt = transitions(prob, test)
    z = np.abs(tt.r[:, prob.vel_idx] / sigma).max(axis=1)
    k = int(np.argmax(z))
    r = test[int(tt.traj[k])]
    dt = np.median(np.diff(r.t))
    k_local = int(np.searchsorted(r.t, tt.t[k]))
    s0 = max(0, k_local - int(round(HORIZON_S / dt)))
    act0 = prob.steps.activations(r.x, r.u, r.t)[s0:s0 + 1] if prob.mj is not None and prob.mj.na else None
    r = recordings.Recording(r.name, r.t[s0:] - 0.0, r.x[s0:], r.u[s0:])
    H = min(len(r.t) - 1, max(2, int(round(2 * HORIZON_S / dt))))
    sims = {label: np.concatenate([r.x[:1], open_loop(prob, r.x[:1], r.u[None, :H], np.diff(r.t[:H + 1])[None], e,
                                                      act0=act0)[0]])
            for label, e in (("approximate", ()), ("corrected", tuple(effs)))}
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
    return _save(fig, out, "heldout_prediction.png")




def residual_analysis(dg: Diagnosis, out: str) -> str:
    """Per velocity coordinate, the corrected model's residual autocorrelation (lags 0-20) and
    its cross-correlation with each actuator's input, with the 95 % bounds of white noise
    (:mod:`pirem.diagnose.residuals`); lag 1 is the measurement noise's own (about -0.5)."""
    entries = dg.report["residual_analysis"]
    fig, axes = plt.subplots(2, len(entries), figsize=(4.2 * len(entries), 5.5), squeeze=False)
    for k, e in enumerate(entries):
        lags = np.arange(len(e["acf"]))
        ax = axes[0, k]
        ax.vlines(lags[1:], 0, e["acf"][1:], color="C0" if not e.get("structure") else "C3")
        ax.axhspan(-e["bound_95"], e["bound_95"], color="0.85")
        ax.axhline(0, color="0.4", lw=0.6)
        ax.set_title(f"{e['coordinate']}: Q = {e['ljung_box_q']:.0f} (lags 2-{lags[-1]}), p = {e['p_value']:.2g}",
                     fontsize=8)
        ax.set_xlabel("lag [samples]")
        ax.set_ylabel("residual autocorrelation")
        ax = axes[1, k]
        for i, (name, c) in enumerate(e["cross"].items()):
            ax.plot(lags, c["ccf"], ".-", color=f"C{i}", lw=0.8, ms=3, label=f"{name} (Q {c['q']:.0f})")
        ax.axhspan(-e["bound_95"], e["bound_95"], color="0.85")
        ax.axhline(0, color="0.4", lw=0.6)
        ax.set_xlabel("lag [samples] (residual after input)")
        ax.set_ylabel("cross-correlation with input")
        if e["cross"]:
            ax.legend(fontsize=6)
    fig.tight_layout()
    return _save(fig, out, "residual_analysis.png")


def plots(dg: Diagnosis, prob: Problem, train, test, out: str) -> list[str]:
    """Every figure that applies, written into ``out``; their paths."""
    files = [residual_over_time(dg, prob, train, out), residual_analysis(dg, out)]
    if dg.effects:
        files.append(effect_fits(dg, prob, out))
    files.append(heldout_prediction(dg, prob, test, out))
    return files
