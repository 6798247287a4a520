"""The re-planning search on the corrected models of finished discovery runs, and whether the
corrected model's success rate predicts the real one.

For each run directory whose diagnosis accepted effects after rollout 1, the corrected model
(f^a + those effects, as the loop builds it) is re-planned on with this code's Config (plus
``--set`` overrides), or, with ``--as-run``, the run's own re-planned pi^a is taken. Printed per
run: the search's seconds, the kept policy's success rate in ``replan.success_draws`` simulated
rollouts on the corrected model, and its success rate in ``--real N`` rollouts of the real
(MuJoCo) plant from the same start spread with measurement noise, plus each one's mean cost.

    python benchmarks/replan_search.py runs/s5/grid/cells/cartpole_50/pirem+discovery/seed*
    python benchmarks/replan_search.py RUN_DIR --as-run --real 32
    python benchmarks/replan_search.py RUN_DIR --set replan.restarts=16,4,2
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from pirem import plant as plants, policy, runs, system  # noqa: E402
from pirem.config import Config, with_overrides  # noqa: E402
from pirem.discovery import corrected_plant  # noqa: E402
from pirem.experience import real_cost  # noqa: E402
from pirem.replan import replan  # noqa: E402
from pirem.search import find_pia, success_rates, task_arrays  # noqa: E402


def _plant_of(run_dir: str) -> plants.Plant:
    with open(os.path.join(run_dir, "config.json")) as f:
        conf = json.load(f)
    path = conf["plant"]
    if not os.path.isfile(path):    # a run made in another checkout: the shipped plant of that name
        path = os.path.splitext(os.path.basename(path))[0]
    return plants.load(path), conf


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run directories with discovery/after_01.json")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--as-run", action="store_true", help="judge the run's own re-planned pi^a (no search)")
    p.add_argument("--real", type=int, default=20, help="real rollouts per run (0: none)")
    args = p.parse_args(argv)
    times, rows = [], []
    for d in args.runs:
        found = runs.load_discovery(d, 1)
        if not found or not found["accepted"]:
            print(f"{d}: no effect accepted after rollout 1; skipped")
            continue
        plant, conf = _plant_of(d)
        cfg = with_overrides(Config(seed=conf["config"]["seed"], progress=False), args.set)
        corrected = corrected_plant(plant, found["accepted"], 1)
        sim, task = system.for_plant(corrected, cfg.approx_max_substep_s, cfg.derived), task_arrays(plant)
        key = jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 1001)       # the loop's key after rollout 1
        t = time.perf_counter()
        if args.as_run:
            params = runs.load_pia(d, 1)
        else:
            start = runs.load_policy_file(os.path.join(d, runs.policy_name(1)))   # the loop's warm start
            line1 = find_pia(plant, cfg, system.for_plant(plant, cfg.approx_max_substep_s, cfg.derived), task, d,
                             None).restarts        # the loop's second continuation's starting points
            t = time.perf_counter()
            params = replan(plant, corrected, sim, found["accepted"], cfg, task, key, start=start,
                            alternatives=line1).params
        seconds = time.perf_counter() - t
        draws = max(cfg.replan.success_draws, 1)
        model = float(success_rates(corrected, cfg, sim, task, jax.tree.map(lambda a: a[None], params),
                                    jax.random.PRNGKey(12345), draws)[0])
        act, rng = policy.controller(params, plant.task.u_max), np.random.default_rng(12345)
        real = []
        for _ in range(args.real):
            x0 = plant.task.start + cfg.eval.start_std * rng.standard_normal(len(plant.task.start))
            tr = plants.rollout(plant, act, rng, x0=x0, noise=cfg.noise)
            real.append((plants.succeeded(plant, tr), real_cost(plant, tr)))
        real_rate = float(np.mean([r[0] for r in real])) if real else float("nan")
        real_j = float(np.mean([r[1] for r in real])) if real else float("nan")
        what = "its own pi^a" if args.as_run else f"search {seconds:.1f} s"
        print(f"{d}: {what}; success on the corrected model {model:.2f} ({draws} draws), "
              f"real {real_rate:.2f} ({args.real} rollouts, mean cost {real_j:.2f})", flush=True)
        times.append(seconds)
        rows.append((model, real_rate))
    if rows:
        m, r = np.array(rows).T
        print(f"{len(rows)} runs: median search {statistics.median(times):.1f} s; corrected-model success "
              f"{np.round(m, 2).tolist()}; real {np.round(r, 2).tolist()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
