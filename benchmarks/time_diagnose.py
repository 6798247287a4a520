"""Time ``python -m pirem.diagnose`` on 8 training trajectories x 500 samples (+ 4 held-out):
``python benchmarks/time_diagnose.py [--repeats 3] [--base pendulum|cartpole]``.

Records a pendulum (or cart-pole) with a concealed one-sided wall spring (benchmarks/hidden.py),
then runs the whole CLI ``--repeats`` times, each a fresh process, one at a time, and
prints the median wall time of the command and the diagnosis time it reports (without
Python and JAX start-up). Writes runs/bench/time_diagnose.json.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

import hidden  # benchmarks/hidden.py, beside this script


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--base", default="pendulum", choices=list(hidden.BASES))
    p.add_argument("--no-gp", action="store_true", help="skip the residual-GP comparison")
    args = p.parse_args(argv)
    work = tempfile.mkdtemp(prefix="pirem-time-diagnose-")
    joint = "hinge" if args.base == "pendulum" else "slider"
    d = hidden.draw(np.random.default_rng(1), base=args.base, kind="unilateral_spring", joint=joint)
    train, test, d = hidden.write_recordings(d, work, 1)
    walls, inner = [], []
    for i in range(args.repeats):
        out = os.path.join(work, f"out{i}")
        cmd = [sys.executable, "-m", "pirem.diagnose", "--approx", args.base, "--train", train, "--test", test,
               "--out", out] + (["--no-gp"] if args.no_gp else [])
        t = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True)
        walls.append(time.perf_counter() - t)
        if r.returncode != 0:
            sys.exit(r.stderr)
        with open(os.path.join(out, "report.json")) as f:
            rep = json.load(f)
        inner.append(rep["seconds"]["total"])
        print(f"repeat {i + 1}: command {walls[-1]:.1f} s, diagnosis {inner[-1]:.1f} s "
              f"({rep['n_transitions']} training transitions)")
    res = {"base": args.base, "draw": repr(d), "command_s": walls, "diagnosis_s": inner,
           "median_command_s": statistics.median(walls), "median_diagnosis_s": statistics.median(inner),
           "cpus": os.cpu_count(), "gp": not args.no_gp}
    print(f"median over {args.repeats}: command {res['median_command_s']:.1f} s, "
          f"diagnosis {res['median_diagnosis_s']:.1f} s")
    os.makedirs(os.path.join("runs", "bench"), exist_ok=True)
    with open(os.path.join("runs", "bench", "time_diagnose.json"), "w") as f:
        json.dump(res, f, indent=2)
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
