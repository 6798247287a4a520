"""Tables and figures of an experiment grid (``pirem.experiments``), from the cells' own files.

Runs that stop at ``max_rollouts`` without solving the task are censored: their
rollout count is a lower bound. Such rows are marked ``≥`` and list how many
seeds solved, so a mean is never read as more than it is.
"""
from __future__ import annotations

import csv
import json
import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pirem.runs import load_metrics  # noqa: E402

COLUMNS = ("rollouts", "real_experience_s", "simulation_time_s", "learning_time_s", "wall_time_s")


def load_cell(path: str):
    """(summary, metrics rows) of a finished cell, or None."""
    s = os.path.join(path, "summary.json")
    if not os.path.exists(s):
        return None
    with open(s) as f:
        summary = json.load(f)
    return summary, load_metrics(path)


def cell_path(cell, out: str, also=()) -> str:
    """The cell's directory under ``out``, or, where ``out`` has no finished run of it, under the
    first of the grid directories ``also`` that has one."""
    for root in (out, *also):
        if os.path.exists(os.path.join(cell.dir(root), "summary.json")):
            return cell.dir(root)
    return cell.dir(out)


def aggregate(out: str, cells, also=()) -> dict:
    """(setting, method) -> dict of per-seed lists and counts (cells found as :func:`cell_path`)."""
    groups: dict = {}
    for c in cells:
        g = groups.setdefault((c.setting, c.method), {"seeds": [], "solved": [], "failed": 0,
                                                      "missing": 0, **{k: [] for k in COLUMNS},
                                                      "metrics": []})
        loaded = load_cell(cell_path(c, out, also))
        if loaded is None:
            failed = os.path.exists(os.path.join(c.dir(out), "failed.json"))
            g["failed" if failed else "missing"] += 1
            continue
        summary, rows = loaded
        g["seeds"].append(c.seed)
        g["solved"].append(bool(summary["solved"]))
        for k in COLUMNS:
            g[k].append(float(summary[k]))
        g["metrics"].append(rows)
    return groups


def _ms(values, digits=1):
    if not values:
        return "–"
    return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"


def table_rows(groups, table: int, settings_meta, paper, labels):
    rows = []
    for (setting, method), g in groups.items():
        meta = settings_meta[setting]
        if meta.table != table:
            continue
        n = len(g["seeds"])
        censored = n > 0 and not all(g["solved"])
        pr = paper.get((setting, method))
        rows.append({
            "method": labels[method], "stiffness_N_per_m": meta.stiffness, "setting": setting,
            "runs": n, "solved": sum(g["solved"]), "failed": g["failed"], "missing": g["missing"],
            "rollouts": ("≥ " if censored else "") + _ms(g["rollouts"]),
            "rollouts_mean": float(np.mean(g["rollouts"])) if n else None,
            "real_experience_s": ("≥ " if censored else "") + _ms(g["real_experience_s"], 0),
            "simulation_time_s": _ms(g["simulation_time_s"], 0),
            "learning_time_s": _ms(g["learning_time_s"], 0),
            "wall_time_s": _ms(g["wall_time_s"], 0),
            "paper_rollouts": pr[0] if pr else None, "paper_real_experience_s": pr[1] if pr else None,
            "paper_simulation_time_s": pr[2] if pr else None, "paper_real_time_s": pr[3] if pr else None,
        })
    rows.sort(key=lambda r: (r["stiffness_N_per_m"], list(labels.values()).index(r["method"])))
    return rows


def write_table(rows, path_md: str, path_csv: str, title: str) -> None:
    keys = list(rows[0].keys()) if rows else ["method"]
    with open(path_csv, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    head = ("| method | stiffness [N/m] | real rollouts | paper | real experience [s] | paper | "
            "simulation time [s] | paper | learning time [s] | run wall time [s] | paper real time [s] "
            "| solved / runs |")
    lines = [f"### {title}", "", head, "|" + "---|" * 12]
    for r in rows:
        paper = {k: "–" if r[k] is None else r[k] for k in r if k.startswith("paper_")}   # a method the paper lacks
        lines.append(
            f"| {r['method']} | {r['stiffness_N_per_m']:g} | {r['rollouts']} | {paper['paper_rollouts']} | "
            f"{r['real_experience_s']} | {paper['paper_real_experience_s']} | {r['simulation_time_s']} | "
            f"{paper['paper_simulation_time_s']} | {r['learning_time_s']} | {r['wall_time_s']} | "
            f"{paper['paper_real_time_s']} | {r['solved']} / {r['runs']}"
            + (f" ({r['failed']} crashed)" if r["failed"] else "")
            + (f" ({r['missing']} not run)" if r["missing"] else "") + " |")
    lines += ["", "mean ± std over seeds; `≥`: some seeds stopped at max_rollouts unsolved, so the "
              "mean is a lower bound. Times are measured on this machine; the paper's are MATLAB's.", ""]
    with open(path_md, "w") as f:
        f.write("\n".join(lines))


def _per_rollout(metric_lists, key):
    """Stack one metric by rollout index over seeds: list of (rollout, values)."""
    by_n: dict = {}
    for rows in metric_lists:
        for r in rows:
            if r.get(key) is not None:
                by_n.setdefault(r["rollout"], []).append(r[key])
    return sorted(by_n.items())


def figure(groups, setting, key, ylabel, title, path, labels, logy=False) -> bool:
    fig, ax = plt.subplots(figsize=(6, 4))
    drawn = False
    for i, method in enumerate(labels):
        g = groups.get((setting, method))
        if not g or not g["metrics"]:
            continue
        series = _per_rollout(g["metrics"], key)
        if not series:
            continue
        n = np.array([s[0] for s in series])
        m = np.array([np.mean(s[1]) for s in series])
        sd = np.array([np.std(s[1]) for s in series])
        ax.errorbar(n + 0.06 * (i - 1), m, yerr=sd, marker="os^"[i % 3], capsize=3, label=labels[method])
        drawn = True
    if not drawn:
        plt.close(fig)
        return False
    ax.set_xlabel("real rollout")
    ax.set_ylabel(ylabel)
    if logy:
        ax.set_yscale("log")
    ax.set_title(title, fontsize=10)
    ax.legend()
    ax.xaxis.get_major_locator().set_params(integer=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write_all(out: str, cells, records, elapsed_s: float, *, settings_meta, paper, labels,
              overrides=(), also=()) -> list[str]:
    groups = aggregate(out, cells, also)
    files = []
    for table, title in ((1, "Table 1: pendulum swing-up against the wall spring"),
                         (2, "Table 2: cart-pole swing-up tied to the wall by a spring")):
        rows = table_rows(groups, table, settings_meta, paper, labels)
        if rows:
            md, cs = os.path.join(out, f"table{table}.md"), os.path.join(out, f"table{table}.csv")
            write_table(rows, md, cs, title)
            files += [md, cs]
    figs = [("pendulum_100", "rms_prediction_error", "RMS state-prediction error",
             "Fig. 3b: pendulum 100 N/m, prediction made before each rollout", "fig3b_rms_prediction_error.png", True),
            ("pendulum_100", "predicted_J", "expected return $J^\\pi$",
             "Fig. 4b: pendulum 100 N/m, mean ± std over seeds", "fig4b_expected_return.png", False),
            ("cartpole_120", "predicted_J", "expected return $J^\\pi$",
             "Fig. 5d: cart-pole 120 N/m, mean ± std over seeds", "fig5d_expected_return.png", False)]
    for setting, key, ylabel, title, name, logy in figs:
        path = os.path.join(out, name)
        if figure(groups, setting, key, ylabel, title, path, labels, logy):
            files.append(path)
    grid_path = os.path.join(out, "grid.json")
    old = {}
    if os.path.exists(grid_path):
        with open(grid_path) as f:
            old = {tuple(r["cell"].values()): r for r in json.load(f).get("cells", [])}
    for r in records:
        old[tuple(r["cell"].values())] = r
    with open(grid_path + ".tmp", "w") as f:
        json.dump({"last_invocation_s": elapsed_s, "overrides": list(overrides),
                   "cells": sorted(old.values(), key=lambda r: tuple(r["cell"].values()))}, f, indent=2)
    os.replace(grid_path + ".tmp", grid_path)
    files.append(grid_path)
    return files


def main(argv=None) -> int:
    """``python -m pirem.report DIR``: the page of a finished run (DIR/index.html), of a
    diagnosis (DIR/report.html beside its report.json) or of a grid (DIR/index.html)."""
    import sys

    from pirem.errors import ArgumentParser, UserError, exits_cleanly
    from pirem.pages import diagnosis, grid, run

    @exits_cleanly
    def cli(argv):
        p = ArgumentParser(prog="python -m pirem.report", description=main.__doc__)
        p.add_argument("dir", help="a pirem.train run directory, a pirem.diagnose output directory or a grid")
        d = p.parse_args(argv).dir
        if not os.path.isdir(d):
            raise UserError(f"{d}: no such directory; pass a run, diagnosis or grid directory")
        if os.path.isfile(os.path.join(d, "report.json")):
            from pirem.runs import read_json

            rep = read_json(os.path.join(d, "report.json"))
            if not isinstance(rep.get("approx"), str) or not isinstance(rep.get("fit"), dict):
                raise UserError(f"{d}/report.json: not a pirem.diagnose report (no 'approx' and 'fit')")
            path = diagnosis.write(d, rep)
        elif os.path.isdir(os.path.join(d, "cells")):
            path = grid.write(d)
        else:
            path = run.write(d)
        print(f"wrote {path}")
        return 0

    return cli(sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    raise SystemExit(main())
