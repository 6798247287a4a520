"""PNG plots of a run directory (matplotlib, Agg backend: no display needed)."""
from __future__ import annotations

import glob
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pirem.runs import load_metrics  # noqa: E402


def residual_prediction(rollout_npz: str, out_png: str) -> None:
    """Fig. 3a: predicted Delta x mean +- 2 sigma against the measured Delta x, and
    the real, approximate and predicted states, for one rollout."""
    r = np.load(rollout_npz)
    names = [str(s) for s in r["state_names"]]
    t, xa = r["t"], r["xa"][: len(r["t"])]
    dx = r["x_meas"] - xa
    has_pred = r["pred_mean"].size > 0
    fig, axes = plt.subplots(2, len(names), figsize=(5 * len(names), 6.5), sharex=True, squeeze=False)
    for i, name in enumerate(names):
        ax = axes[0, i]
        ax.plot(t, r["x_true"][:, i], "k", label="real (MuJoCo)")
        ax.plot(t, xa[:, i], "C0--", label="approximate model, $x^a$")
        if has_pred:
            m = xa[:, i] + r["pred_mean"][: len(t), i]
            ax.plot(t, m, "C3", label="PI-REM prediction, $x^a + \\Delta x$")
        ax.set_ylabel(name)
        ax.legend(fontsize=8)
        ax = axes[1, i]
        ax.plot(t, dx[:, i], "k.", ms=4, label="measured $\\Delta x$")
        if has_pred:
            m = r["pred_mean"][: len(t), i]
            s = 2 * np.sqrt(np.maximum(r["pred_cov"][: len(t), i, i], 0.0))
            ax.plot(t, m, "C3", label="predicted mean")
            ax.fill_between(t, m - s, m + s, color="C3", alpha=0.25, label="$\\pm 2\\sigma$")
        ax.set_ylabel(f"$\\Delta$ {name}")
        ax.set_xlabel("t [s]")
        ax.legend(fontsize=8)
    fig.suptitle(f"{os.path.basename(rollout_npz)}: residual predicted before the rollout vs measured")
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)


def returns(run_dir: str, out_png: str) -> None:
    """Real cost and predicted expected return J per rollout."""
    rows = load_metrics(run_dir)
    n = [r["rollout"] for r in rows]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    ax.plot(n, [r["real_cost"] for r in rows], "ko-", label="real cost $\\sum_t c(x_t)$")
    pj = [(r["rollout"], r["predicted_J"]) for r in rows if r["predicted_J"] is not None]
    if pj:
        ax.plot(*zip(*pj), "C3s--", label="expected return $J^\\pi$ (predicted)")
    for r in rows:
        if r["success"]:
            ax.annotate("success", (r["rollout"], r["real_cost"]), textcoords="offset points", xytext=(4, 6))
    ax.set_xlabel("real rollout")
    ax.set_ylabel("cost")
    ax.set_xticks(n)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)


def run_plots(run_dir: str) -> list[str]:
    files = sorted(glob.glob(os.path.join(run_dir, "rollouts", "rollout_*.npz")))
    out = []
    if files:
        p = os.path.join(run_dir, "plots", "residual_prediction_last.png")
        residual_prediction(files[-1], p)
        out.append(p)
    p = os.path.join(run_dir, "plots", "expected_return.png")
    returns(run_dir, p)
    out.append(p)
    return out
