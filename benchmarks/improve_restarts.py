"""``python benchmarks/improve_restarts.py [--k 1 2 4 8] [--steps 50] [--timeout 300]``: what k
starting points of the policy improvement cost against one (issue 21, item 4).

For each problem — PI-REM's residual GP at the pendulum's and the cart-pole's sizes (the 128-point
cap, D = 2 (d + 1), the plant's horizon) and PILCO at the GPflow peer's (n = 160, D = 4, E = 3,
H = 40) — and each k, one subprocess compiles the improvement's chunk of ``--steps`` Adam steps
(``learn._improve_chunk`` for one start, the vmapped ``learn._improve_restarts_chunk`` for k, on
``learn.Residual`` or ``learn.Dynamics``), then times it (median of ``--repeats`` after compilation). A
subprocess that gives no result within ``--timeout`` s is reported as wedged: the restarts
program batches the moment matching's small LAPACK calls over the restarts (see
``pia_opt.restart_returns`` for why that is watched). Prints ms per Adam step, the ratio to one
start, and writes ``runs/bench/improve_restarts.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

CHILD = r"""
import json, statistics, sys, time
sys.path.insert(0, "benchmarks")
import jax, jax.numpy as jnp
import pirem
from pirem import learn, optim, pia_opt, plant as plants, policy
from pirem.predict import Nominal
from pirem.types import Gaussian
from bench import random_posterior
problem, k, steps, repeats = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
key = jax.random.PRNGKey(0)
lr = 0.01
if problem == "pilco":
    d, n, H = 3, 160, 40
    post = random_posterior(key, n, d + 1, d)
    x0 = Gaussian(jnp.zeros(d), 0.01 * jnp.eye(d))
    task = learn.TaskArrays(jnp.zeros(d), jnp.ones(d), jnp.asarray(0.5), jnp.asarray(2.0))
    one = lambda s: learn._improve_chunk(s, learn.Dynamics(post, x0, H), task, steps, lr)
    many = lambda s: learn._improve_restarts_chunk(s, learn.Dynamics(post, x0, H), task, steps, lr)
else:
    p = plants.load(problem)
    d, H, n = len(p.state_names), p.horizon, 128
    post = random_posterior(key, n, 2 * (d + 1), d)
    nominal = Nominal(jnp.zeros((H + 1, d)), jnp.zeros((H, 1)))
    x0 = Gaussian(jnp.zeros(d), 1e-4 * jnp.eye(d))
    task = learn.TaskArrays(jnp.zeros(d), jnp.asarray(p.task.goal), jnp.asarray(p.task.cost_width),
                            jnp.asarray(p.task.u_max))
    one = lambda s: learn._improve_chunk(s, learn.Residual(post, nominal, x0), task, steps, lr)
    many = lambda s: learn._improve_restarts_chunk(s, learn.Residual(post, nominal, x0), task, steps, lr)
params = policy.init_params(jax.random.fold_in(key, 1), jnp.zeros(d), jnp.ones(d), 30)
if k == 0:      # the single-start program train.py runs at improve.restarts = 1
    fn, s0 = one, optim.OptState(params, optim.adam(lr).init(params), params, jnp.asarray(jnp.inf))
else:
    fn, s0 = many, optim.fresh_states(learn.restart_starts(params, key, abs(k), 0.1), lr)
if k < 0:       # -k restarts in groups of optim.RESTARTS_PER_PROGRAM, one thread per core
    fn = lambda s, f=fn: optim.on_cores(f, s, None)
t = time.perf_counter(); jax.block_until_ready(fn(s0)); compile_s = time.perf_counter() - t
times = []
for _ in range(repeats):
    t = time.perf_counter(); jax.block_until_ready(fn(s0)); times.append(time.perf_counter() - t)
print(json.dumps({"per_step_s": statistics.median(times) / steps, "compile_s": compile_s}))
"""

PROBLEMS = ("models/pendulum_wall.xml", "models/cartpole_spring.xml", "pilco")


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python benchmarks/improve_restarts.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--k", type=int, nargs="+", default=[1, 2, 4, 8, -8],
                    help="restarts per run; negative: that many in groups of 4 on the cores' threads")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--timeout", type=float, default=300.0)
    ap.add_argument("--problems", nargs="+", default=list(PROBLEMS))
    args = ap.parse_args(argv)
    rows = []
    for problem in args.problems:
        base = None
        for k in [0] + args.k:
            try:
                r = subprocess.run([sys.executable, "-c", CHILD, problem, str(k), str(args.steps), str(args.repeats)],
                                   capture_output=True, text=True, timeout=args.timeout, check=False)
                if r.returncode != 0:
                    raise RuntimeError(r.stderr.strip().splitlines()[-1:])
                row = json.loads(r.stdout.strip().splitlines()[-1])
            except subprocess.TimeoutExpired:
                row = {"wedged": True}
            except RuntimeError as e:
                row = {"failed": str(e)}
            row.update(problem=problem, k=k)
            rows.append(row)
            what = ("one start, the single-start program" if k == 0 else f"k = {k} restarts, one vmapped program"
                    if k > 0 else f"k = {-k} restarts, groups of {4} on the cores")
            if "per_step_s" not in row:
                print(f"{problem:28s} {what:40s} {'WEDGED' if row.get('wedged') else row['failed']}", flush=True)
                continue
            base = row["per_step_s"] if k == 0 else base
            ratio = f"{row['per_step_s'] / base:5.2f}x one start" if base else ""
            print(f"{problem:28s} {what:40s} {1e3 * row['per_step_s']:8.2f} ms per Adam step  {ratio}  "
                  f"(compile {row['compile_s']:.1f} s)", flush=True)
    os.makedirs("runs/bench", exist_ok=True)
    with open("runs/bench/improve_restarts.json", "w") as f:
        json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
