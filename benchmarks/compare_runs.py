"""Whether two sets of run directories hold the same results, for a change that should not change
any: ``python benchmarks/compare_runs.py BEFORE_ROOT AFTER_ROOT``.

Each directory under BEFORE_ROOT is compared with the one of the same name under AFTER_ROOT:
``summary.json`` with the times left out, and every array of every ``rollouts/*.npz`` and
``policies/*.npz`` exactly (``np.array_equal``; the metrics row and generator state stored in a
rollout's ``meta`` less their seconds). Prints one line per run; exits 1 if any differs.
"""
from __future__ import annotations

import glob
import json
import os
import sys

import numpy as np

TIMES = {"wall_time_s", "simulation_time_s", "learning_time_s", "discovery_time_s", "replan_time_s", "run_dir",
         "gp_fit_s", "policy_opt_s", "wall_s", "seconds", "replan_s"}


def strip(d):
    """``d`` without its timing keys, at every depth."""
    if isinstance(d, dict):
        return {k: strip(v) for k, v in d.items() if k not in TIMES}
    if isinstance(d, list):
        return [strip(v) for v in d]
    return d


def differences(a: str, b: str) -> list[str]:
    """What differs between run directories a and b (empty: the same results)."""
    out = []
    sa, sb = (strip(json.load(open(os.path.join(x, "summary.json")))) for x in (a, b))
    out += [f"summary {k}: {sa.get(k)!r} != {sb.get(k)!r}" for k in sorted(set(sa) | set(sb)) if sa.get(k) != sb.get(k)]
    files = sorted(glob.glob(os.path.join(a, "rollouts", "*.npz")) + glob.glob(os.path.join(a, "policies", "*.npz")))
    for f in files:
        g = os.path.join(b, os.path.relpath(f, a))
        if not os.path.isfile(g):
            out.append(f"{os.path.relpath(f, a)}: missing")
            continue
        za, zb = np.load(f), np.load(g)
        for k in sorted(set(za.files) | set(zb.files)):
            if k not in za.files or k not in zb.files:
                out.append(f"{os.path.relpath(f, a)}: {k} in one only")
            elif k == "meta":
                if strip(json.loads(str(za[k]))) != strip(json.loads(str(zb[k]))):
                    out.append(f"{os.path.relpath(f, a)}: meta")
            elif za[k].shape != zb[k].shape or not np.array_equal(za[k], zb[k]):
                out.append(f"{os.path.relpath(f, a)}: {k}")
    return out


def main(argv=None) -> int:
    before, after = (argv or sys.argv[1:])[:2]
    bad = 0
    for run in sorted(os.listdir(before)):
        a, b = os.path.join(before, run), os.path.join(after, run)
        if not os.path.isfile(os.path.join(a, "summary.json")):
            continue
        if not os.path.isfile(os.path.join(b, "summary.json")):
            print(f"{run}: not finished in {after}")
            bad += 1
            continue
        diff = differences(a, b)
        n = len(glob.glob(os.path.join(a, "rollouts", "*.npz")) + glob.glob(os.path.join(a, "policies", "*.npz")))
        print(f"{run}: " + ("identical" if not diff else "DIFFERENT: " + "; ".join(diff[:5]))
              + f" (summary less times, {n} npz files)")
        bad += bool(diff)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
