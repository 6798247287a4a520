"""Time whole PI-REM runs of the CLI: ``python benchmarks/time_train.py [PLANT] [--seeds 0 1 2 3 4]``.

Each seed is one ``python -m pirem.train`` subprocess, run one after another on
an otherwise idle machine. The first run can be done with a cold JAX
compilation cache (``--cold``: a fresh empty cache directory), the others
reuse the cache the way a user's second run does. Prints a table, then the
per-phase profile (``summary.json``'s ``profile_s``, :mod:`pirem.profile`: pi^a and its
stages, the real rollouts, discovery, the re-planning search's warm start, batches, success
rates and polish, the GP fit, the policy improvement, the evaluation, JAX's tracing,
lowering and XLA compilation) as medians over the seeds, and writes
``runs/bench/time_train-<plant>-<time>/result.json`` with every run's summary.json (each
run's printed log beside its summary: ``seed<S>/stdout.log``).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("plant", nargs="?", default="models/pendulum_wall.xml")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--cold", action="store_true", help="use a fresh, empty JAX compilation cache")
    p.add_argument("--set", action="append", default=[])
    args = p.parse_args(argv)
    env = dict(os.environ)
    if args.cold:
        env["PIREM_JAX_CACHE"] = tempfile.mkdtemp(prefix="pirem-jax-cache-")
    name = os.path.splitext(os.path.basename(args.plant))[0]
    out_root = os.path.join("runs", "bench", f"time_train-{name}-{time.strftime('%Y%m%d-%H%M%S')}")
    rows = []
    for seed in args.seeds:
        out = os.path.join(out_root, f"seed{seed}")
        cmd = [sys.executable, "-m", "pirem.train", args.plant, "--seed", str(seed), "--out", out, "--quiet"]
        for s in args.set:
            cmd += ["--set", s]
        t = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, env=env)
        elapsed = time.perf_counter() - t
        if os.path.isdir(out):    # the run's own log (its re-plan's decisions), beside its summary
            with open(os.path.join(out, "stdout.log"), "w") as f:
                f.write(r.stdout)
        if r.returncode != 0:
            print(r.stderr[-2000:], file=sys.stderr)
            sys.exit(r.returncode)
        with open(os.path.join(out, "summary.json")) as f:
            s = json.load(f)
        s["process_s"] = elapsed
        rows.append(s)
        print(f"seed {seed}: solved={s['solved']} rollouts={s['rollouts']} eval={s['eval_success_rate']} "
              f"wall={s['wall_time_s']:.1f}s (process {elapsed:.1f}s) sim={s['simulation_time_s']:.1f}s "
              f"learn={s['learning_time_s']:.1f}s", flush=True)
    walls = [r["process_s"] for r in rows]
    result = {
        "plant": args.plant, "cold_cache_first": args.cold, "runs": rows,
        "median_process_s": statistics.median(walls),
        "solved_in_2": sum(r["solved"] and r["rollouts"] <= 2 for r in rows),
        "mean_rollouts": statistics.mean(r["rollouts"] for r in rows),
    }
    os.makedirs(out_root, exist_ok=True)
    with open(os.path.join(out_root, "result.json"), "w") as f:
        json.dump(result, f, indent=2)
    print_profile(rows)
    print(f"median process time {result['median_process_s']:.1f} s; solved in <= 2 rollouts: "
          f"{result['solved_in_2']}/{len(rows)}; mean rollouts {result['mean_rollouts']:.2f}")
    print(f"written: {out_root}/result.json")


def print_profile(rows: list[dict]) -> None:
    """Each phase's median seconds over the runs (0 where a run had no such phase), nested
    phases indented under their parent; the process time's median beside them."""
    names = sorted({k for r in rows for k in r.get("profile_s", {})})
    if not names:
        return
    print("\nphase (median over the runs; a parent includes its children)         s")
    for name in names:
        v = statistics.median(r.get("profile_s", {}).get(name, 0.0) for r in rows)
        depth = name.count("/")
        print(f"  {'  ' * depth}{name.split('/')[-1]:<{66 - 2 * depth}} {v:7.2f}")
    print(f"  {'process (python -m pirem.train, start to exit)':<66} "
          f"{statistics.median(r['process_s'] for r in rows):7.2f}")


if __name__ == "__main__":
    main()
