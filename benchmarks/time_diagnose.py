"""Time ``python -m pirem.diagnose`` on 8 training trajectories x 500 samples (+ 4 held-out):
``python benchmarks/time_diagnose.py [--repeats 3] [--base pendulum|cartpole]``; or on the
recordings of kept blind-suite draws, ``--kept runs/blind/keep2035/more49 ...`` (each DIR with
train/, test/ and the suite's diagnosis/report.json, whose approximate model it reuses): the
default command (residual-GP comparison and plots included), once per draw.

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

import hidden  # benchmarks/hidden.py, beside this script
import numpy as np


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--base", default="pendulum", choices=list(hidden.BASES))
    p.add_argument("--no-gp", action="store_true", help="skip the residual-GP comparison")
    p.add_argument("--kept", nargs="+", default=None, metavar="DIR", help="time kept blind-suite draws instead")
    args = p.parse_args(argv)
    if args.kept:
        return time_kept(args.kept, args.no_gp)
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


def time_kept(dirs, no_gp: bool) -> None:
    """The default CLI on each kept draw's recordings, one at a time, into a temporary --out."""
    rows = []
    for d in dirs:
        with open(os.path.join(d, "diagnosis", "report.json")) as f:
            kept = json.load(f)
        # an analytic model by its name (its paper parameters), an MJCF model by its file
        approx = kept["approx"] if kept["approx_source"] == "seed parameters" else kept["approx_source"]
        out = tempfile.mkdtemp(prefix="pirem-time-kept-")
        os.rmdir(out)
        cmd = [sys.executable, "-m", "pirem.diagnose", "--approx", approx, "--train", os.path.join(d, "train"),
               "--test", os.path.join(d, "test"), "--out", out] + (["--no-gp"] if no_gp else [])
        t = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t
        if r.returncode != 0:
            sys.exit(r.stderr)
        with open(os.path.join(out, "report.json")) as f:
            rep = json.load(f)
        n_train = len(os.listdir(os.path.join(d, "train")))
        rows.append({"dir": d, "approx": approx, "train_recordings": n_train, "command_s": wall,
                     "diagnosis_s": rep["seconds"]["total"], "effects": [e["effect"] for e in rep["effects"]]})
        print(f"{d}: {os.path.basename(approx)}, {n_train} training recordings: command {wall:.1f} s, "
              f"diagnosis {rep['seconds']['total']:.1f} s; {', '.join(rows[-1]['effects']) or 'nothing'}", flush=True)
        shutil.rmtree(out, ignore_errors=True)
    walls = [r["command_s"] for r in rows]
    print(f"command: median {statistics.median(walls):.1f} s, max {max(walls):.1f} s over {len(rows)}")
    os.makedirs(os.path.join("runs", "bench"), exist_ok=True)
    with open(os.path.join("runs", "bench", "time_diagnose_kept.json"), "w") as f:
        json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
