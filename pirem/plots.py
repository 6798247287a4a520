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
    """Fig. 3a: the real state against the approximate model's x^a and the learned
    model's prediction (mean +- 2 sigma) made before the rollout; for PI-REM also
    the residual Delta x = x^r - x^a, predicted against measured."""
    r = np.load(rollout_npz)
    names = [str(s) for s in r["state_names"]]
    method = str(r["method"]) if "method" in r else "pirem"
    t = r["t"]
    n = len(t)
    has_xa = r["xa"].size > 0
    has_res = r["pred_mean"].size > 0
    has_x = "pred_x_mean" in r and r["pred_x_mean"].size > 0
    rows = 2 if has_xa and method == "pirem" else 1
    fig, axes = plt.subplots(rows, len(names), figsize=(4.2 * len(names), 3.3 * rows + 0.5),
                             sharex=True, squeeze=False)
    label = {"pirem": "PI-REM prediction, $x^a + \\Delta x$"}.get(method, f"{method} prediction")
    for i, name in enumerate(names):
        ax = axes[0, i]
        ax.plot(t, r["x_true"][:, i], "k", label="real (MuJoCo)")
        if has_xa:
            ax.plot(t, r["xa"][:n, i], "C0--", label="approximate model, $x^a$")
        if has_x and r["pred_x_cov"].size > 0:
            m = r["pred_x_mean"][:n, i]
            s = 2 * np.sqrt(np.maximum(r["pred_x_cov"][:n, i, i], 0.0))
            ax.plot(t, m, "C3", label=label)
            ax.fill_between(t, m - s, m + s, color="C3", alpha=0.2)
        ax.set_ylabel(name)
        ax.legend(fontsize=7)
        if rows == 2:
            ax = axes[1, i]
            ax.plot(t, r["x_meas"][:, i] - r["xa"][:n, i], "k.", ms=4, label="measured $\\Delta x$")
            if has_res:
                m = r["pred_mean"][:n, i]
                s = 2 * np.sqrt(np.maximum(r["pred_cov"][:n, i, i], 0.0))
                ax.plot(t, m, "C3", label="predicted mean")
                ax.fill_between(t, m - s, m + s, color="C3", alpha=0.25, label="$\\pm 2\\sigma$")
            ax.set_ylabel(f"$\\Delta$ {name}")
            ax.legend(fontsize=7)
        axes[-1, i].set_xlabel("t [s]")
    fig.suptitle(f"{os.path.basename(rollout_npz)} ({method}): prediction made before the rollout vs measured")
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
