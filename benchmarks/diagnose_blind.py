"""The blind suite of ``pirem.diagnose``: ``python benchmarks/diagnose_blind.py [--draws 24] [--seed 2026]``.

Each draw hides physics in a MuJoCo plant (``benchmarks/hidden.py``: kind, joint,
magnitude, location at random), writes 8 training and 4 held-out recordings of
10 s at 50 Hz from it, runs ``python -m pirem.diagnose`` on them in a fresh
process that is told nothing about the draw, and then scores its report.json:
the right effect and coordinate first, parameters within 25 %, and at least half
of the held-out error above the truth's removed (``hidden.score``, ``hidden.heldout_ok``:
the truth's error is the approximate model's with the hidden effects as the vocabulary
writes them, the floor that the recordings' noise leaves). The draws mix one effect
(most), no effect, two effects at once, and an effect barely excited in the
training data. Prints each draw, the accuracy per category and overall, the
coverage of the 95 % intervals, and the diagnosis times (median, max);
writes runs/bench/diagnose_blind.json.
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
from concurrent.futures import ThreadPoolExecutor

import hidden  # benchmarks/hidden.py, beside this script
import hidden_more  # benchmarks/hidden_more.py: MJCF models, several joints, constants, one recording, out of vocabulary
import numpy as np


def plan(n: int, rng: np.random.Generator):
    """Categories for n draws: ~1/8 none, ~1/8 two effects, ~1/12 barely excited, the rest one."""
    n_none = max(1, n // 8)
    n_two = max(1, n // 8)
    n_barely = max(1, n // 12)
    cats = ["none"] * n_none + ["two"] * n_two + ["barely"] * n_barely
    cats += ["one"] * (n - len(cats))
    draws = []
    for c in cats:
        if c == "none":
            draws.append(hidden.Draw(str(rng.choice(list(hidden.BASES))), ()))
        elif c == "two":
            draws.append(hidden.draw(rng, n_effects=2))
        elif c == "barely":
            draws.append(hidden.draw(rng, barely=True))
        else:
            draws.append(hidden.draw(rng))
    return draws


def run_one(i: int, d: hidden.Draw, seed: int, root: str) -> dict:
    work = os.path.join(root, f"draw{i:02d}")
    t0 = time.perf_counter()
    train, test, d = hidden.write_recordings(d, work, seed)
    out = os.path.join(work, "diagnosis")
    t1 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pirem.diagnose", "--approx", d.base, "--train", train,
                        "--test", test, "--out", out, "--no-plots"], capture_output=True, text=True)
    wall = time.perf_counter() - t1
    if r.returncode != 0:
        return {"i": i, "ok": False, "why": [f"diagnose failed: {r.stderr.strip()[-300:]}"],
                "category": "error", "draw": d, "wall_s": wall}
    with open(os.path.join(out, "report.json")) as f:
        rep = json.load(f)
    floor = hidden.truth_error(d.base, test, [(h.kind, h.joint, h.params, "") for h in d.effects]) \
        if d.effects else None
    s = hidden.score(d, rep, floor)
    cov = hidden.coverage(d, rep)
    return {"i": i, **s, "coverage": cov, "draw": d, "wall_s": wall, "record_s": t1 - t0,
            "diagnose_s": rep["seconds"]["total"],
            "found": [(e["effect"], e["coordinate"], e["params"]) for e in rep["effects"]],
            "fit": rep["fit"], "truth_error": floor}


def run_more(i: int, case: hidden_more.Case, seed: int, root: str) -> dict:
    """One draw of the extended suite: record, diagnose blind in a fresh process, score."""
    work = os.path.join(root, f"more{i:02d}")
    train, test = case.write(work, seed)
    out = os.path.join(work, "diagnosis")
    t1 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pirem.diagnose", "--approx", case.approx, "--train", train,
                        "--test", test, "--out", out, "--no-plots", "--no-gp"], capture_output=True, text=True)
    wall = time.perf_counter() - t1
    if r.returncode != 0:
        return {"i": i, "ok": False, "why": [f"diagnose failed: {r.stderr.strip()[-300:]}"],
                "category": case.category, "draw": case, "wall_s": wall}
    with open(os.path.join(out, "report.json")) as f:
        rep = json.load(f)
    floor = hidden.truth_error(case.approx, test, case.truth) if case.truth else None
    return {"i": i, **hidden_more.score(case, rep, floor), "coverage": hidden_more.coverage(case, rep), "draw": case,
            "wall_s": wall, "diagnose_s": rep["seconds"]["total"], "truth_error": floor,
            "found": [(e["effect"], e["joint"] + (f" [{e.get('actuator') or e['params'].get('name')}]"
                                                  if e["effect"] in ("actuator_gain", "parameter") else ""),
                       e["params"]) for e in rep["effects"]], "fit": rep["fit"]}


def rescore_more(i: int, case, seed: int, root: str) -> dict:
    """For --rescore: the saved report of the extended suite's draw i, scored again."""
    f = os.path.join(root, f"more{i:02d}", "diagnosis", "report.json")
    if not os.path.isfile(f):
        return {"i": i, "ok": False, "why": ["no report saved"], "category": case.category, "draw": case, "wall_s": 0.0}
    with open(f) as fh:
        rep = json.load(fh)
    test = os.path.join(root, f"more{i:02d}", "test")
    floor = hidden.truth_error(case.approx, test, case.truth) if case.truth and os.path.isdir(test) else None
    return {"i": i, **hidden_more.score(case, rep, floor), "coverage": hidden_more.coverage(case, rep), "draw": case,
            "truth_error": floor, "wall_s": rep["seconds"]["total"], "diagnose_s": rep["seconds"]["total"], "fit": rep["fit"],
            "found": [(e["effect"], e["joint"], e["params"]) for e in rep["effects"]]}


def describe(d) -> str:
    if isinstance(d, hidden_more.Case):
        return d.describe()
    if not d.effects:
        return f"{d.base}: nothing hidden"
    parts = []
    for h in d.effects:
        ps = ", ".join(f"{k} {v:.3g}" if not isinstance(v, str) else f"{k} {v}" for k, v in h.params.items())
        parts.append(f"{h.kind} on {h.joint} ({ps})")
    return f"{d.base}{' [barely excited]' if d.barely else ''}: " + " + ".join(parts)


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--draws", type=int, default=24)
    p.add_argument("--seed", type=int, default=2026, help="seed of the draws (the diagnosis never sees it)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--keep", help="directory to keep recordings and reports in (default: a temporary one)")
    p.add_argument("--suite", choices=("classic", "more", "all"), default="all",
                   help="classic: the analytic plants' force laws; more: hidden_more's categories; all: both")
    p.add_argument("--per-category", type=int, default=5, help="draws per category of the 'more' suite")
    p.add_argument("--categories", help="comma-separated categories of the 'more' suite to run (default: all)")
    p.add_argument("--rescore", action="store_true",
                   help="score the extended suite's reports already in --keep again (same seed and "
                        "suite), running nothing")
    args = p.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    draws = plan(args.draws, rng) if args.suite != "more" else []
    more = [] if args.suite == "classic" else [hidden_more.draw(c, np.random.default_rng([args.seed, k, n]))
                                              for k, c in enumerate(hidden_more.CATEGORIES)
                                              for n in range(args.per_category)
                                              if not args.categories or c in args.categories.split(",")]
    root = args.keep or tempfile.mkdtemp(prefix="pirem-blind-")
    t0 = time.perf_counter()
    run_more_ = rescore_more if args.rescore else run_more   # --rescore: the extended suite's saved reports
    with ThreadPoolExecutor(args.workers) as pool:
        futs = [] if args.rescore else [pool.submit(run_one, i, d, args.seed * 1000 + i, root)
                                        for i, d in enumerate(draws)]
        futs += [pool.submit(run_more_, len(draws) + i, c, args.seed * 1000 + len(draws) + i, root)
                 for i, c in enumerate(more)]
        results = []
        for f in futs:
            r = f.result()
            results.append(r)
            mark = "ok  " if r["ok"] else "MISS"
            print(f"{mark} draw {r['i']:2d} [{r['category']}] {describe(r['draw'])}", flush=True)
            if r.get("found") is not None:
                found = "; ".join(f"{k} on {c} {json.dumps(pp)}" for k, c, pp in r["found"]) or "nothing"
                print(f"       found: {found}; held-out {r['fit']['before']:.3f} -> {r['fit']['after']:.3f}"
                      + (f" (the truth's {r['truth_error']:.3f})" if r.get("truth_error") is not None else "") + "; "
                      f"diagnosis {r['diagnose_s']:.1f} s (command {r['wall_s']:.1f} s)")
            for w in r["why"]:
                print(f"       why: {w}")
    total = time.perf_counter() - t0
    acc = float(np.mean([r["ok"] for r in results]))
    cats = {}
    for r in results:
        cats.setdefault(r["category"], []).append(r["ok"])
    hit = sum(r.get("coverage", (0, 0))[0] for r in results)
    tot = sum(r.get("coverage", (0, 0))[1] for r in results)
    times = [r["wall_s"] for r in results]
    print(f"\naccuracy {acc:.0%} ({sum(r['ok'] for r in results)}/{len(results)}); " +
          ", ".join(f"{c} {sum(v)}/{len(v)}" for c, v in sorted(cats.items())))
    print(f"95% interval coverage over matched parameters: {hit}/{tot}" + (f" ({hit / tot:.0%})" if tot else ""))
    print(f"diagnose command: median {statistics.median(times):.1f} s, max {max(times):.1f} s "
          f"({args.workers} at a time on {os.cpu_count()} cores); suite {total:.0f} s")
    os.makedirs(os.path.join("runs", "bench"), exist_ok=True)
    with open(os.path.join("runs", "bench", "diagnose_blind" + ("_rescored" if args.rescore else "") + ".json"), "w") as f:
        json.dump({"accuracy": acc, "categories": {c: [sum(v), len(v)] for c, v in cats.items()},
                   "coverage": [hit, tot], "seed": args.seed, "draws": len(results), "suite": args.suite,
                   "results": [{**{k: v for k, v in r.items() if k != "draw"}, "draw": describe(r["draw"])}
                               for r in results]}, f, indent=2, default=str)


if __name__ == "__main__":
    main()
