"""``python -m pirem.experiments paper``: the paper's comparison (Tables 1-2, Figs. 3b, 4b, 5d).

Runs a grid of plant settings x methods x seeds, each cell one
``python -m pirem.train`` process (so a crash is contained and recorded),
in parallel over local processes or over a Ray cluster (``--ray ADDRESS``,
``--ray auto`` for a running cluster, ``--ray local`` to start one here).
A cell whose ``summary.json`` exists is finished and is never redone; a cell that was
killed mid-run is continued with ``pirem.train --resume`` (no completed rollout is
repeated); a cell that failed is rerun from scratch. So an interrupted grid resumes where it
stopped; a failed cell is retried. ``--extend`` continues the finished cells that stopped
unsolved below the grid's ``max_rollouts`` up to it; ``--also DIR`` reports over cells of
other grid directories too (slices run with their own ``--out``).
Results, under ``--out`` (default ``runs/paper``):

    cells/<setting>/<method>/seed<N>/   each run's own directory
    table1.md|csv, table2.md|csv        mean +- std over seeds, beside the paper's numbers
    fig3b_rms_prediction_error.png      pendulum 100 N/m, per rollout
    fig4b_expected_return.png           pendulum 100 N/m, J per rollout
    fig5d_expected_return.png           cart-pole 120 N/m, J per rollout
    grid.json                           every cell: status, seconds, error
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import shutil
import subprocess
import sys
import time
from typing import NamedTuple

from tqdm.auto import tqdm

from pirem.errors import ArgumentParser, UserError, exits_cleanly
from pirem.loop import METHODS as LOOP_METHODS
from pirem.pages import grid as grid_page

# A grid column: a method of pirem.loop, with discovery off (the paper's methods, PI-REM's
# residual GP with eq. 7's zero prior mean) or on, and settings of its own. The last two are the
# discovery issue's ablations: the diagnosis without the residual model, and the re-planning
# search without the diagnosis.
COLUMNS = {m: (m, "off", ("gp.prior_mean=zero",) if m == "pirem" else ()) for m in LOOP_METHODS} | {
    "pirem+discovery": ("pirem", "on", ()), "pilco+pia+discovery": ("pilco+pia", "on", ()),
    "pirem+replan-search": ("pirem", "off", ("pia.robust=true", "gp.prior_mean=zero"))}
METHODS = tuple(LOOP_METHODS)   # the paper's three, as pirem.loop defines them
METHOD_LABEL = {"pirem": "PI-REM", "pilco": "PILCO", "pilco+pia": "PILCO+π^a",
                "pirem+discovery": "PI-REM + discovery", "pilco+pia+discovery": "PILCO+π^a + discovery",
                "pirem+replan-search": "PI-REM, re-planning search, no discovery"}


class Setting(NamedTuple):
    name: str
    plant: str
    table: int
    stiffness: float


SETTINGS = {s.name: s for s in [
    Setting("pendulum_100", "models/pendulum_wall.xml", 1, 100),
    Setting("pendulum_200", "models/pendulum_wall_200.xml", 1, 200),
    Setting("pendulum_500", "models/pendulum_wall_500.xml", 1, 500),
    Setting("cartpole_25", "models/cartpole_spring.xml", 2, 25),
    Setting("cartpole_50", "models/cartpole_spring_50.xml", 2, 50),
    Setting("cartpole_120", "models/cartpole_spring_120.xml", 2, 120),
]}

# The paper's Tables 1 and 2: (rollouts, real experience s, simulation time s, total time s).
PAPER = {
    ("pendulum_100", "pirem"): (2, 8, 340, 212), ("pendulum_100", "pilco"): (6, 24, 0, 1306),
    ("pendulum_100", "pilco+pia"): (5, 20, 340, 992),
    ("pendulum_200", "pirem"): (3, 12, 410, 410), ("pendulum_200", "pilco"): (4, 16, 0, 624),
    ("pendulum_200", "pilco+pia"): (4, 16, 410, 624),
    ("pendulum_500", "pirem"): (2, 4, 602, 602), ("pendulum_500", "pilco"): (3, 6, 0, 821),
    ("pendulum_500", "pilco+pia"): (3, 6, 602, 821),
    ("cartpole_25", "pirem"): (2, 8, 996, 218), ("cartpole_25", "pilco"): (5, 20, 0, 996),
    ("cartpole_25", "pilco+pia"): (5, 20, 996, 996),
    ("cartpole_50", "pirem"): (3, 12, 405, 405), ("cartpole_50", "pilco"): (6, 24, 0, 1415),
    ("cartpole_50", "pilco+pia"): (6, 24, 405, 1415),
    ("cartpole_120", "pirem"): (15, 30, 405, 2328), ("cartpole_120", "pilco"): (23, 46, 0, 6816),
    ("cartpole_120", "pilco+pia"): (21, 42, 405, 5623),
}


class Grid(NamedTuple):
    settings: tuple[str, ...]
    methods: tuple[str, ...]
    seeds: tuple[int, ...]
    overrides: tuple[str, ...] = ()


GRIDS = {
    "paper": Grid(tuple(SETTINGS), METHODS + ("pirem+discovery",), (0, 1, 2, 3, 4)),
    # The discovery issue's ablations, on the cart-pole rows
    "ablations": Grid(("cartpole_25", "cartpole_50", "cartpole_120"), ("pilco+pia+discovery", "pirem+replan-search"),
                      (0, 1, 2, 3, 4)),
    # A minute-scale slice for CI: every method once on the 100 N/m pendulum, cut short.
    "smoke": Grid(("pendulum_100",), METHODS, (0,),
                  ("max_rollouts=2", "pia.iters=40", "pia.restarts=2", "pia.attempts=1",
                   "improve.iters=50", "gp.steps=20", "eval.rollouts=1")),
}


class Cell(NamedTuple):
    setting: str
    method: str
    seed: int

    def dir(self, out: str) -> str:
        return os.path.join(out, "cells", self.setting, self.method, f"seed{self.seed}")


def _pick(text: str | None, valid, what: str) -> tuple:
    if text is None:
        return tuple(valid)
    items = tuple(t.strip() for t in text.split(",") if t.strip())
    for t in items:
        if t not in valid:
            raise UserError(f"unknown {what} '{t}'; valid: {', '.join(valid)}")
    return items


def _seeds(text: str | None, default) -> tuple[int, ...]:
    if text is None:
        return tuple(default)
    out = []
    try:
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            out.extend(range(int(lo), int(hi) + 1) if hi else [int(lo)])
    except ValueError:
        raise UserError(f"--seeds {text}: expected e.g. 0-4 or 0,2,5") from None
    return tuple(out)


def cell_command(cell: Cell, out: str, overrides) -> list[str]:
    method, discover, own = COLUMNS[cell.method]
    cmd = [sys.executable, "-m", "pirem.train", SETTINGS[cell.setting].plant, "--method", method,
           f"--{'' if discover == 'on' else 'no-'}discover", "--seed", str(cell.seed), "--out", cell.dir(out),
           "--quiet", "--no-plots"]
    for o in (*own, *overrides):
        cmd += ["--set", o]
    return cmd


def run_cell(cell: Cell, out: str, overrides, cwd: str, extend_to: int | None = None, retries: int = 1) -> dict:
    """Run one cell as its own process; record its outcome in the cell's directory.
    ``extend_to``: continue a finished cell that stopped unsolved up to that many rollouts
    (``pirem.train --resume DIR --max-rollouts N``); ``retries``: how often a run killed by a
    signal (a killed worker, not a failed run) is continued at once with ``--resume``."""
    d = os.path.join(cwd, cell.dir(out)) if not os.path.isabs(out) else cell.dir(out)
    cmd = cell_command(cell, out, overrides)
    interrupted = os.path.isfile(os.path.join(d, "config.json")) and not os.path.isfile(os.path.join(d, "failed.json"))
    if interrupted:
        # killed mid-run (no summary.json, no recorded failure), or finished and to be extended:
        # continue it, repeating no rollout
        cmd = [sys.executable, "-m", "pirem.train", "--resume", cell.dir(out), "--quiet", "--no-plots"]
        if extend_to is not None and os.path.isfile(os.path.join(d, "summary.json")):
            cmd += ["--max-rollouts", str(extend_to)]      # a killed extension has its cap already
    elif os.path.exists(d):
        shutil.rmtree(d)                      # a failed attempt or an empty directory: start clean
    t0 = time.perf_counter()
    # the cell's process dies with this one (pirem.runs.die_with_parent): a killed grid leaves no
    # run writing its cell behind, and the rerun resumes the cell alone
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True,
                          env=dict(os.environ, PIREM_PARENT_PID=str(os.getpid())))
    seconds = time.perf_counter() - t0
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "stdout.log"), "a") as f:
        f.write(proc.stdout + proc.stderr)
    if proc.returncode == 0 and os.path.exists(os.path.join(d, "summary.json")):
        return {"cell": cell._asdict(), "status": "done", "seconds": seconds}
    if proc.returncode < 0 and os.path.isfile(os.path.join(d, "config.json")) and retries > 0:
        # killed by a signal (not a failure of the run): continue it from its completed rollouts
        with open(os.path.join(d, "stdout.log"), "a") as f:
            f.write(f"\n[pirem.experiments: the run was killed by signal {-proc.returncode}; resuming it]\n")
        rec = run_cell(cell, out, overrides, cwd, extend_to, retries - 1)
        return rec | {"seconds": rec["seconds"] + seconds}
    err = (proc.stderr.strip().splitlines() or proc.stdout.strip().splitlines() or ["(no output)"])[-1]
    rec = {"cell": cell._asdict(), "status": "failed", "seconds": seconds,
           "returncode": proc.returncode, "error": err}
    with open(os.path.join(d, "failed.json"), "w") as f:
        json.dump(rec, f, indent=2)
    return rec


def finished(cell: Cell, out: str) -> bool:
    return os.path.exists(os.path.join(cell.dir(out), "summary.json"))


def extendable(cell: Cell, out: str, max_rollouts: int) -> bool:
    """A finished cell that stopped unsolved at fewer than ``max_rollouts`` rollouts."""
    try:
        with open(os.path.join(cell.dir(out), "summary.json")) as f:
            s = json.load(f)
    except (OSError, ValueError):
        return False
    return not s["solved"] and s["rollouts"] < max_rollouts


def _ray_run_cell(ray, address: str, workers: int):
    if address == "local":
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)
    return ray.remote(num_cpus=1)(run_cell)


def run_grid(cells: list[Cell], out: str, overrides, workers: int, ray_address: str | None = None,
             progress: bool = True, extend_to: int | None = None) -> list[dict]:
    """Run the unfinished cells (and, with ``extend_to``, the finished cells that stopped unsolved
    below it); return one record per cell run now."""
    todo = [c for c in cells if not finished(c, out) or (extend_to is not None and extendable(c, out, extend_to))]
    cwd = os.getcwd()
    records = []
    bar = tqdm(total=len(cells), initial=len(cells) - len(todo), desc="grid", unit="run",
               disable=not progress)
    if ray_address is not None:
        try:
            import ray
        except ImportError:
            raise UserError("--ray needs Ray: pip install 'ray>=2.9' (or pip install -e '.[ray]')") from None
        remote = _ray_run_cell(ray, ray_address, workers)
        pending = {remote.remote(c, out, overrides, cwd, extend_to): c for c in todo}
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    pending.pop(ref)
                    records.append(ray.get(ref))
                    _report(bar, records[-1])
        finally:
            ray.shutdown()
    else:
        with cf.ThreadPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(run_cell, c, out, overrides, cwd, extend_to) for c in todo]
            for fut in cf.as_completed(futures):
                records.append(fut.result())
                _report(bar, records[-1])
    bar.close()
    return records


def _report(bar, rec):
    c = rec["cell"]
    name = f"{c['setting']}/{c['method']}/seed{c['seed']}"
    if rec["status"] != "done":
        tqdm.write(f"FAILED {name}: {rec['error']}")
    bar.set_postfix_str(f"last: {name} {rec['seconds']:.0f}s")
    bar.update(1)


def parse_args(argv):
    p = ArgumentParser(prog="python -m pirem.experiments", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("grid", help=f"which grid: {', '.join(GRIDS)}")
    p.add_argument("--out", default=None, help="output directory (default runs/<grid>)")
    p.add_argument("--settings", default=None, help=f"comma list, subset of: {', '.join(SETTINGS)}")
    p.add_argument("--methods", default=None, help=f"comma list, subset of: {', '.join(COLUMNS)}")
    p.add_argument("--seeds", default=None, help="e.g. 0-4 or 0,2")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a pirem.config setting for every cell, e.g. --set max_rollouts=15")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="parallel runs (default: the number of CPU cores)")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="spread the grid over a Ray cluster: an address, 'auto', or 'local'")
    p.add_argument("--extend", action="store_true",
                   help="also continue finished cells that stopped unsolved below this grid's "
                        "max_rollouts (e.g. a grid first run with --set max_rollouts=6) up to it")
    p.add_argument("--also", action="append", default=[], metavar="GRID_DIR",
                   help="for the tables and figures, read the cells that --out has not finished "
                        "from this grid directory too (repeatable, first found wins), e.g. slices "
                        "run with their own --out")
    p.add_argument("--report-only", action="store_true", help="write tables and figures, run nothing")
    p.add_argument("--quiet", action="store_true")
    return p.parse_args(argv)


@exits_cleanly
def main(argv=None):
    from pirem import report
    from pirem.config import Config, with_overrides

    args = parse_args(argv)
    if args.grid not in GRIDS:
        raise UserError(f"unknown grid '{args.grid}'; valid: {', '.join(GRIDS)}")
    grid = GRIDS[args.grid]
    settings = _pick(args.settings, grid.settings, "setting")
    methods = _pick(args.methods, tuple(COLUMNS) if args.methods else grid.methods, "method")
    seeds = _seeds(args.seeds, grid.seeds)
    overrides = tuple(grid.overrides) + tuple(args.set)
    cfg = with_overrides(Config(), list(overrides))    # bad --set fails here, before any run
    if args.workers < 1:
        raise UserError(f"--workers {args.workers}: must be at least 1")
    for d in args.also:
        if not os.path.isdir(os.path.join(d, "cells")):
            raise UserError(f"--also {d}: not a grid directory (no cells/ in it)")
    out = args.out or os.path.join("runs", args.grid)
    # Method-major: every PI-REM cell first, then the baselines, so a grid cut short
    # still has the method's own rows complete.
    order = sorted(methods, key=lambda m: ("pirem+discovery", "pilco+pia+discovery", "pirem+replan-search",
                                           "pirem", "pilco+pia", "pilco").index(m))
    cells = [Cell(s, m, k) for m in order for s in settings for k in seeds]
    os.makedirs(out, exist_ok=True)
    t0 = time.perf_counter()
    records = [] if args.report_only else run_grid(cells, out, overrides, args.workers, args.ray,
                                                   progress=not args.quiet,
                                                   extend_to=cfg.max_rollouts if args.extend else None)
    elapsed = time.perf_counter() - t0
    files = report.write_all(out, cells, records, elapsed, settings_meta=SETTINGS, paper=PAPER,
                             labels=METHOD_LABEL, overrides=overrides, also=tuple(args.also))
    files.append(grid_page.write(out))
    failed = [r for r in records if r["status"] != "done"]
    print(f"{len(records)} runs now ({len(failed)} failed) in {elapsed:.0f} s; "
          f"{sum(any(finished(c, root) for root in (out, *args.also)) for c in cells)}"
          f"/{len(cells)} cells finished" + (f" (with {', '.join(args.also)})" if args.also else ""))
    for f in files:
        print(f"wrote {f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
