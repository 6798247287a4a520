"""Why the cart-pole rows are hard here: ``python benchmarks/cartpole_spin.py CELLS_DIR [...]``.

CELLS_DIR is a grid's ``cells/<setting>`` directory (e.g. ``runs/paper/cells/cartpole_25``).
For every method and seed it reads the recorded rollouts and counts

* the rollouts in which the pole goes *over the top*: |theta| > 2 pi at some time, i.e. the
  pole passed an upright (pi or -pi) and fell down the far side to hanging (theta = 0 is
  hanging; the success rule takes angles modulo 2 pi);
* whether pi^a's own first rollout (PI-REM and PILCO+pi^a) spins;
* the largest predicted standard deviation of theta (rad) the model gave for each rollout
  (its long-term prediction made before the rollout).

Prints one line per method and writes ``<CELLS_DIR>/spin.json`` and, for the first directory,
``docs/figures/cartpole_spin.png`` with ``--figure``: the true theta(t) of every seed's first
(pi^a) rollout beside the nominal trajectory, and one PI-REM prediction (mean +- 2 sd) against
the rollout it predicted.
"""
from __future__ import annotations

import argparse
import glob
import json
import os

import numpy as np

METHODS = ("pirem", "pilco+pia", "pilco")


def rollout_files(cells: str, method: str, seed: int) -> list[str]:
    return sorted(glob.glob(os.path.join(cells, method, f"seed{seed}", "rollouts", "rollout_*.npz")))


def spins(theta: np.ndarray) -> bool:
    return bool(np.max(np.abs(theta)) > 2 * np.pi)


def summarise(cells: str) -> dict:
    out = {}
    for m in METHODS:
        seeds = {}
        for s in range(10):
            fs = rollout_files(cells, m, s)
            if not fs:
                continue
            rows = []
            for f in fs:
                with np.load(f) as z:
                    cov = z["pred_x_cov"]
                    rows.append({"spins": spins(z["x_true"][:, 2]),
                                 "max_pred_sd_theta": float(np.sqrt(cov[:, 2, 2]).max()) if cov.size else None})
            seeds[s] = rows
        if seeds:
            out[m] = seeds
    return out


def print_summary(cells: str, summary: dict) -> None:
    print(cells)
    for m, seeds in summary.items():
        rows = [r for v in seeds.values() for r in v]
        pattern = " ".join("".join("O" if r["spins"] else "." for r in v) for v in seeds.values())
        sds = [r["max_pred_sd_theta"] for r in rows if r["max_pred_sd_theta"] is not None]
        first = sum(v[0]["spins"] for v in seeds.values())
        print(f"  {m:10s} {len(rows):3d} rollouts, {sum(r['spins'] for r in rows):3d} over the top "
              f"(first rollout: {first}/{len(seeds)} seeds)  [{pattern}]  "
              f"max predicted sd(theta): median {np.median(sds) if sds else float('nan'):.1f} rad")


def figure(cells: str, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for s in range(10):
        fs = rollout_files(cells, "pirem", s)
        if not fs:
            continue
        with np.load(fs[0]) as z:
            a.plot(z["t"], z["x_true"][:, 2], label=f"seed {s}: real")
            if s == 0:
                a.plot(z["t"], z["xa"][: len(z["t"]), 2], "k--", lw=2, label="seed 0: nominal x^a")
    a.axhline(np.pi, color="grey", lw=0.8)
    a.set(xlabel="t [s]", ylabel="theta [rad]", title="pi^a's real rollout (rollout 1) per seed")
    a.legend(fontsize=7)
    fs = rollout_files(cells, "pirem", 0)
    if len(fs) > 1:
        with np.load(fs[1]) as z:
            mu, sd = z["pred_x_mean"][:, 2], np.sqrt(z["pred_x_cov"][:, 2, 2])
            t = z["t"][: len(mu)]
            b.fill_between(t, mu - 2 * sd, mu + 2 * sd, alpha=0.3, label="PI-REM prediction, +- 2 sd")
            b.plot(t, mu, label="prediction mean")
            b.plot(z["t"], z["x_true"][:, 2], "k", label="real")
        b.axhline(np.pi, color="grey", lw=0.8)
        b.set(xlabel="t [s]", ylabel="theta [rad]", title="seed 0, rollout 2: predicted vs real")
        b.legend(fontsize=7)
    fig.suptitle(os.path.basename(os.path.normpath(cells)))
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    print(f"wrote {path}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("cells", nargs="+")
    p.add_argument("--figure", default=None, help="write the figure for the first directory here")
    args = p.parse_args(argv)
    for i, cells in enumerate(args.cells):
        if not os.path.isdir(cells):
            raise SystemExit(f"{cells}: not a directory (expected a grid's cells/<setting>)")
        s = summarise(cells)
        print_summary(cells, s)
        with open(os.path.join(cells, "spin.json"), "w") as f:
            json.dump(s, f, indent=1)
        if i == 0 and args.figure:
            figure(cells, args.figure)


if __name__ == "__main__":
    main()
