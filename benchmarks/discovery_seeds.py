"""PI-REM with discovery over seeds, through the CLI: ``python benchmarks/discovery_seeds.py
[--plants cartpole_spring ...] [--seeds 0-9] [--workers 2] [--out runs/discovery] [-- EXTRA...]``.

Runs ``python -m pirem.train PLANT --seed S --quiet --no-plots`` per (plant, seed) (the 120 N/m
cart-pole capped at 15 rollouts, the others at 10), ``--workers`` at a time, skips cells with a
summary.json, and prints per seed: solved, rollouts, eval success, discovered effects, wall time;
then per plant the median rollouts and the count solved in <= 2 and <= 3. Writes
``OUT/table.md``."""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

CAP = {"cartpole_spring_120": 15}


def seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


STALL_S = 900   # a run whose directory has not changed for this long is killed and resumed


def _newest(d: str) -> float:
    times = [os.path.getmtime(os.path.join(r, f)) for r, _, fs in os.walk(d) for f in fs]
    return max(times, default=os.path.getmtime(d) if os.path.isdir(d) else 0.0)


def _run_watched(cmd: list[str], d: str, tries: int = 3) -> tuple[int, str]:
    """Run a pirem.train command; if its run directory stalls for STALL_S (XLA's CPU runtime has
    been seen to wedge, every thread waiting, see docs/results.md), kill it and continue it with
    --resume (deterministic: the uninterrupted run's result). (exit status, output)."""
    log = ""
    for _ in range(tries):
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        out = []
        reader = threading.Thread(target=lambda: out.append(p.stdout.read()), daemon=True)
        reader.start()
        while p.poll() is None:
            time.sleep(10)
            if os.path.isdir(d) and time.time() - _newest(d) > STALL_S:
                p.kill()
                p.wait()
                break
        reader.join()
        log += "".join(out)
        if p.returncode != -9 or not os.path.isfile(os.path.join(d, "config.json")):
            return p.returncode, log
        log += f"\n[stalled for {STALL_S} s: killed, resuming]\n"
        cmd = [sys.executable, "-m", "pirem.train", "--resume", d, "--quiet", "--no-plots"]
    return 1, log + "stalled again; giving up"


def run(plant: str, seed: int, out: str, extra: list[str]) -> dict:
    d = os.path.join(out, f"{plant}-seed{seed}")
    f = os.path.join(d, "summary.json")
    if not os.path.isfile(f):
        if os.path.isdir(d):
            subprocess.run(["rm", "-rf", d], check=True)
        cmd = [sys.executable, "-m", "pirem.train", plant, "--seed", str(seed), "--quiet", "--no-plots",
               "--out", d, "--max-rollouts", str(CAP.get(plant, 10)), *extra]
        code, log = _run_watched(cmd, d)
        with open(d + ".log", "w") as fh:
            fh.write(log)
        if code != 0:
            return {"plant": plant, "seed": seed, "error": (log.strip().splitlines() or ["?"])[-1]}
    with open(f) as fh:
        return {**json.load(fh), "plant": plant, "seed": seed}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--plants", nargs="+", default=["cartpole_spring", "cartpole_spring_50", "cartpole_spring_120",
                                                   "pendulum_wall", "pendulum_wall_200", "pendulum_wall_500"])
    p.add_argument("--seeds", default="0-9")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default=os.path.join("runs", "discovery"))
    args, extra = p.parse_known_args()
    extra = [a for a in extra if a != "--"]
    os.makedirs(args.out, exist_ok=True)
    jobs = [(pl, s) for pl in args.plants for s in seeds(args.seeds)]
    with ThreadPoolExecutor(args.workers) as ex:
        res = list(ex.map(lambda j: run(j[0], j[1], args.out, extra), jobs))
    lines = ["| plant | seed | solved | rollouts | eval | discovered | wall s |", "|---|---|---|---|---|---|---|"]
    for r in res:
        if "error" in r:
            lines.append(f"| {r['plant']} | {r['seed']} | error: {r['error']} | | | | |")
            continue
        found = "; ".join(f"{e['effect']} {e['coordinate']} after {e['after_rollout']}"
                          for e in r.get("discovered_effects", [])) or "none"
        ev = "" if r["eval_success_rate"] is None else f"{r['eval_success_rate']:.1f}"
        lines.append(f"| {r['plant']} | {r['seed']} | {r['solved']} | {r['rollouts']} | {ev} | {found} | "
                     f"{r['wall_time_s']:.0f} |")
    lines += ["", "| plant | seeds | solved | median rollouts | <= 2 | <= 3 | median wall s |", "|---|---|---|---|---|---|---|"]
    for pl in args.plants:
        rs = [r for r in res if r["plant"] == pl and "error" not in r]
        if not rs:
            continue
        n = [r["rollouts"] for r in rs]
        lines.append(f"| {pl} | {len(rs)} | {sum(r['solved'] for r in rs)} | {statistics.median(n):g} | "
                     f"{sum(r['solved'] and r['rollouts'] <= 2 for r in rs)} | "
                     f"{sum(r['solved'] and r['rollouts'] <= 3 for r in rs)} | "
                     f"{statistics.median(r['wall_time_s'] for r in rs):.0f} |")
    text = "\n".join(lines)
    print(text)
    with open(os.path.join(args.out, "table.md"), "w") as fh:
        fh.write(text + "\n")


if __name__ == "__main__":
    main()
