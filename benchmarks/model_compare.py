"""The residual GP against PILCO's dynamics GP on the same data:
``python benchmarks/model_compare.py CELLS_DIR [CELLS_DIR ...] [--data-method pirem] [--fits 3] [--figure F]``.

CELLS_DIR is a grid's ``cells/<setting>`` directory (e.g. ``runs/paper/cells/cartpole_25``).
For each seed, the recorded real rollouts of one method (``--data-method``; PI-REM's and
PILCO+pi^a's rollouts carry pi^a's nominal trajectory) are split: the models are fitted on
rollouts 1..j and tested on rollout j + 1, for j = 1..``--fits``. Both models see exactly the
same rollouts and the same fitting (``pirem.dataset.fit_gp`` with the run's GP settings), so the
only difference is what the GP models:

* residual (PI-REM, eq. 7): inputs (x^a_t, u^a_t, Delta x_t, Delta u_t), targets
  Delta x_{t+1} - Delta x_t;
* dynamics (PILCO): inputs (x_t, u_t), targets x_{t+1} - x_t;
* for comparison only (one-step, no long-term prediction; not a method of this package): a
  residual taken at the real state, inputs (x_t, u_t), targets x_{t+1} - f^a(x_t, u_t), which
  keeps the approximate model's known variation out of what the GP must learn.

It reports, on the held-out rollout,

* the **one-step** error of the predicted real state x_{t+1} from the measured x_t and the
  applied u_t (both models' errors are the error in x_{t+1}, in the same units), as RMS per state
  coordinate divided by the RMS of that coordinate's real increment x_{t+1} - x_t on the test
  rollout (1.0 = no better than predicting no change), and the mean negative log predictive
  density (NLPD, nats per coordinate and step);
* the same one-step error split by how far the real rollout is from pi^a's nominal: steps
  where |Delta x_t| / cost width is below 1 in every coordinate ("near") or not ("far");
* the **long-term** RMS error of the moment-matched prediction of the held-out rollout under the
  policy that produced it (the run's own ``rms_prediction_error`` measure: the predicted real
  state mean against the true state, over all coordinates and steps).

Writes ``CELLS_DIR/model_compare.<data-method>.json`` and prints one line per (seed, j) and the medians.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np

from pirem import gp, plant as plants, runs, system
from pirem.config import from_dict as config_from_dict
from pirem.dataset import dynamics_data, fit_gp, residual_data
from pirem.predict import Nominal, dynamics_gp_input, propagate, propagate_state
from pirem.search import start_covariance, task_arrays
from pirem.types import Gaussian


def parse_seeds(text: str) -> list[int]:
    a, _, b = text.partition("-")
    return list(range(int(a), int(b or a) + 1))


def load_rollouts(run_dir: str) -> list[dict]:
    out = []
    for f in sorted(glob.glob(os.path.join(run_dir, "rollouts", "rollout_*.npz"))):
        with np.load(f) as z:
            out.append({k: z[k] for k in ("x_true", "x_meas", "u", "xa", "ua")})
    return out


def real_residual_data(traj, fa):
    """A residual taken at the real state (not the paper's eq. 7; for comparison only): inputs
    (x_t, u_t), targets x_{t+1} - f^a(x_t, u_t), on the measured states. Its one-step prediction
    of x_{t+1} is f^a(x_t, u_t) + the GP's."""
    n = traj.u.shape[0]
    x, u = np.asarray(traj.x_meas[:n]), np.asarray(traj.u)
    return np.asarray(dynamics_gp_input(x, u)), np.asarray(traj.x_meas[1:n + 1]) - np.asarray(fa(x, u))


def as_traj(r: dict):
    return types.SimpleNamespace(u=r["u"], x_meas=r["x_meas"], x_true=r["x_true"])


def one_step(post, hyper, X, Y):
    """Errors (n, E) and Gaussian NLPD (n, E) of the GP's predictive at each test input."""
    mean, var = jax.vmap(lambda x: gp.predict(post, jnp.asarray(x)))(jnp.asarray(X))
    var = np.asarray(var) + np.exp(2 * np.asarray(hyper.log_noise_std))[None, :]
    err = np.asarray(Y) - np.asarray(mean)
    nlpd = 0.5 * (np.log(2 * np.pi * var) + err ** 2 / var)
    return err, nlpd


def compare(cells: str, data_method: str, seeds: list[int], fits: int) -> list[dict]:
    plant = None
    rows = []
    for seed in seeds:
        run_dir = os.path.join(cells, data_method, f"seed{seed}")
        rolls = load_rollouts(run_dir)
        if len(rolls) < 2:
            print(f"seed {seed}: {len(rolls)} rollouts in {run_dir}; need 2", file=sys.stderr)
            continue
        with open(os.path.join(run_dir, "config.json")) as f:
            config = json.load(f)
        if plant is None:
            plant = plants.load(runs.plant_file(config, run_dir))
            cfg = config_from_dict(config.get("config", {}))   # the run's GP settings
            sim, jtask = system.for_plant(plant, cfg.approx_max_substep_s), task_arrays(plant)
            # f^a over one control period, batched: the real-state residual's known part
            fa = jax.jit(jax.vmap(sim.step)) if sim.differentiable else None
            d = len(plant.state_names)
            noise_cov = start_covariance(plant)   # the run's own prediction start
            width = np.broadcast_to(np.asarray(plant.task.cost_width, dtype=float), (d,))
        nominal = Nominal(jnp.asarray(rolls[0]["xa"]), jnp.asarray(rolls[0]["ua"]))
        for j in range(1, min(fits, len(rolls) - 1) + 1):
            train, test = [as_traj(r) for r in rolls[:j]], as_traj(rolls[j])
            n = len(test.u)
            dx_test = test.x_meas - np.asarray(nominal.xa)[: n + 1]
            near = np.all(np.abs(dx_test[:n]) / width[None, :] < 1.0, axis=1)
            inc_rms = np.sqrt(np.mean((test.x_meas[1:] - test.x_meas[:-1]) ** 2, axis=0))
            row = {"seed": seed, "fit_on": j, "test_rollout": j + 1, "n_train": 0,
                   "near_steps": int(near.sum()), "steps": int(n)}
            policy = runs.load_policy(run_dir, j + 1)
            models = [("residual", lambda t: residual_data(t, nominal)), ("dynamics", dynamics_data)]
            if fa is not None:
                models.append(("real_residual", lambda t: real_residual_data(t, fa)))
            for name, make in models:
                parts = [make(t) for t in train]
                X, Y = np.concatenate([x for x, _ in parts]), np.concatenate([y for _, y in parts])
                row["n_train"] = len(X)
                post, hyper = fit_gp(X, Y, cfg.gp)   # the run's own line 6
                Xt, Yt = make(test)
                err, nlpd = one_step(post, hyper, Xt, Yt)
                srmse = np.sqrt(np.mean(err ** 2, axis=0)) / inc_rms

                def split(mask):
                    if not mask.any():
                        return None
                    return float(np.mean(np.sqrt(np.mean(err[mask] ** 2, axis=0)) / inc_rms))

                m = len(test.x_true)
                row[name] = {
                    "one_step_srmse": srmse.tolist(),
                    "one_step_srmse_mean": float(np.mean(srmse)),
                    "one_step_srmse_near": split(near),
                    "one_step_srmse_far": split(~near),
                    "nlpd": float(np.mean(nlpd)),
                    "long_term_rms": None,
                }
                if name == "real_residual":
                    continue      # no long-term prediction: f^a is not moment-matched here
                if name == "residual":
                    pred = propagate(policy, post, nominal, Gaussian(jnp.zeros(d), noise_cov),
                                     jtask.goal, jtask.width, jtask.u_max)
                    x_pred = np.asarray(nominal.xa) + np.asarray(pred.mean)
                else:
                    pred = propagate_state(policy, post, Gaussian(jtask.start, noise_cov), jtask.goal,
                                           jtask.width, jtask.u_max, plant.horizon)
                    x_pred = np.asarray(pred.mean)
                row[name]["long_term_rms"] = float(np.sqrt(np.mean((x_pred[:m] - test.x_true) ** 2)))
            r, dyn = row["residual"], row["dynamics"]
            print(f"seed {seed} fit on 1..{j} ({row['n_train']} pts) -> rollout {j + 1} "
                  f"[{row['near_steps']}/{n} steps near nominal]: one-step sRMSE residual "
                  f"{r['one_step_srmse_mean']:.3f} / dynamics {dyn['one_step_srmse_mean']:.3f}; NLPD "
                  f"{r['nlpd']:.2f} / {dyn['nlpd']:.2f}; long-term RMS {r['long_term_rms']:.2f} / "
                  f"{dyn['long_term_rms']:.2f}"
                  + (f"; real-state residual one-step {row['real_residual']['one_step_srmse_mean']:.3f}"
                     if "real_residual" in row else ""), flush=True)
            rows.append(row)
    return rows


def medians(rows: list[dict]) -> dict:
    """Medians over the fits, and counts of the fits where one model is the better."""
    out = {}
    names = ("residual", "dynamics") + (("real_residual",) if all("real_residual" in r for r in rows) else ())
    for name in names:
        out[name] = {}
        for key in ("one_step_srmse_mean", "one_step_srmse_near", "one_step_srmse_far", "nlpd",
                    "long_term_rms"):
            v = [r[name][key] for r in rows if r[name][key] is not None]
            out[name][key] = float(np.median(v)) if v else None
    n = len(rows)
    one = [r["residual"]["one_step_srmse_mean"] / r["dynamics"]["one_step_srmse_mean"] for r in rows]
    lt = [r["residual"]["long_term_rms"] / r["dynamics"]["long_term_rms"] for r in rows]
    out["fits"] = n
    out["residual_lower_one_step"] = sum(x < 1 for x in one)
    out["residual_lower_long_term"] = sum(x < 1 for x in lt)
    out["residual_2x_lower_long_term"] = sum(x < 0.5 for x in lt)
    out["residual_2x_higher_long_term"] = sum(x > 2 for x in lt)
    if "real_residual" in out:
        out["real_residual_lower_one_step_than_dynamics"] = sum(
            r["real_residual"]["one_step_srmse_mean"] < r["dynamics"]["one_step_srmse_mean"] for r in rows)
        out["real_residual_lower_one_step_than_residual"] = sum(
            r["real_residual"]["one_step_srmse_mean"] < r["residual"]["one_step_srmse_mean"] for r in rows)
    return out


def summary_lines(med: dict) -> list[str]:
    fmt = lambda v: "-" if v is None else f"{v:.3f}"  # noqa: E731
    lines = []
    for name in [k for k in ("residual", "dynamics", "real_residual") if k in med]:
        m = med[name]
        lines.append(f"median {name:13s}: one-step sRMSE {fmt(m['one_step_srmse_mean'])} (near nominal "
                     f"{fmt(m['one_step_srmse_near'])}, far {fmt(m['one_step_srmse_far'])}), NLPD "
                     f"{fmt(m['nlpd'])}, long-term RMS {fmt(m['long_term_rms'])}")
    n = med["fits"]
    lines.append(f"residual GP lower: one-step in {med['residual_lower_one_step']}/{n} fits, long-term in "
                 f"{med['residual_lower_long_term']}/{n} (2x lower in {med['residual_2x_lower_long_term']}, "
                 f"2x higher in {med['residual_2x_higher_long_term']})")
    if "real_residual" in med:
        lines.append(f"real-state residual lower one-step than the dynamics GP in "
                     f"{med['real_residual_lower_one_step_than_dynamics']}/{n} fits, than eq. (7)'s in "
                     f"{med['real_residual_lower_one_step_than_residual']}/{n}")
    return lines


def plot(results: list[tuple[str, dict]], path: str) -> None:
    """One-step and long-term errors, residual GP (y) against dynamics GP (x), one point per fit."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6))
    keys = (("one_step_srmse_mean", "one-step error (RMS / RMS of the increment)"),
            ("long_term_rms", "long-term prediction RMS error (state units)"))
    for ax, (key, title) in zip(axes, keys):
        lo, hi = np.inf, 0.0
        for i, (label, res) in enumerate(results):
            x = np.array([r["dynamics"][key] for r in res["rows"]])
            y = np.array([r["residual"][key] for r in res["rows"]])
            ax.loglog(x, y, "o", ms=5, alpha=0.8, color=f"C{i}", label=label)
            lo, hi = min(lo, x.min(), y.min()), max(hi, x.max(), y.max())
            if key == "one_step_srmse_mean" and all("real_residual" in r for r in res["rows"]):
                yr = np.array([r["real_residual"][key] for r in res["rows"]])
                ax.loglog(x, yr, "x", ms=5, alpha=0.8, color=f"C{i}")
                lo, hi = min(lo, yr.min()), max(hi, yr.max())
        ax.loglog([lo, hi], [lo, hi], "k--", lw=1)
        ax.set_xlabel("PILCO's dynamics GP"); ax.set_ylabel("PI-REM's residual GP (eq. 7)")
        ax.set_title(title, fontsize=10)
    axes[0].set_ylabel("a residual GP")
    axes[0].legend(fontsize=8, title="o: eq. (7)'s residual GP\nx: a real-state residual GP", title_fontsize=8)
    fig.suptitle("Same rollouts, same fitting: below the diagonal the residual GP predicts better", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cells", nargs="+", help="grid cells/<setting> directories")
    ap.add_argument("--data-method", default="pirem", choices=("pirem", "pilco+pia"),
                    help="whose recorded rollouts both models are fitted on (default pirem)")
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--fits", type=int, default=3, help="fit on rollouts 1..j for j = 1..FITS")
    ap.add_argument("--reuse", action="store_true",
                    help="read a directory's model_compare.<data-method>.json where it exists")
    ap.add_argument("--figure", help="also draw every directory's fits into this PNG")
    args = ap.parse_args(argv)
    results = []
    for cells in args.cells:
        file = os.path.join(cells, f"model_compare.{args.data_method}.json")
        if args.reuse and os.path.isfile(file):
            with open(file) as f:
                res = json.load(f)
            res["medians"] = medians(res["rows"])    # a file from an older version lacks newer counts
            print(f"== {cells}: {file}")
        else:
            if not os.path.isdir(cells):
                print(f"{cells}: not a directory (expected a grid's cells/<setting>)", file=sys.stderr)
                return 2
            print(f"== {cells}: fitting on the {args.data_method} rollouts", flush=True)
            rows = compare(cells, args.data_method, parse_seeds(args.seeds), args.fits)
            if not rows:
                print(f"{cells}: no seed with 2 or more rollouts of {args.data_method}", file=sys.stderr)
                return 2
            res = {"data_method": args.data_method, "rows": rows, "medians": medians(rows)}
            with open(file, "w") as f:
                json.dump(res, f, indent=1)
        print("\n".join(summary_lines(res["medians"])))
        results.append((os.path.basename(os.path.normpath(cells)), res))
    if args.figure:
        plot(results, args.figure)
    return 0


if __name__ == "__main__":
    sys.exit(main())
