"""``python benchmarks/lapack_wedge.py [--restarts 64] [--timeout 120]``: the XLA CPU wedge of
the pi^a search, reproduced and shown gone (issue 21, reliability).

Runs 5 chunks of 50 Adam steps of the pendulum's pi^a search over R restarts twice, each in a
subprocess with a time limit: as the search was written before (the whole step vmapped over
restarts, so each policy's 30-point Cholesky and its solves are one batched LAPACK call) and as
it is now (``pia_opt.pia_chunk``: the Cholesky one restart at a time under ``lax.map``). With
jaxlib 0.10.2 on this 2-core machine the first wedges at R = 64 every time (the LAPACK kernel
waits in ``jax::ParallelBatchMap`` for work its own thread pool never runs; process idle at 0 %
CPU); the second finishes."""
from __future__ import annotations

import argparse
import subprocess
import sys
import time

CHILD = r"""
import sys, time
import jax, jax.numpy as jnp
import pirem
from pirem import learn, optim, pia_opt, policy, system, plant as plants
from pirem.search import policy_spread, task_arrays
form, R = sys.argv[1], int(sys.argv[2])
p = plants.load("models/pendulum_wall.xml")
sim, task = system.for_plant(p, 0.02), task_arrays(p)
params = policy.init_params(jax.random.PRNGKey(0), task.start, policy_spread(p, task), 30, n=R)
x0s = task.start[None] + 0.05 * jax.random.normal(jax.random.PRNGKey(1), (8, 2))
noise = 0.01 * jax.random.normal(jax.random.PRNGKey(2), (8, p.horizon, 2))
s = optim.OptState(params, jax.vmap(optim.adam(0.03).init)(params), params, jnp.full(R, jnp.inf))
loss = lambda q: pia_opt.approx_return(q, sim, task, x0s, p.horizon, noise)
batched = jax.jit(jax.vmap(lambda st: optim.adam_chunk(loss, 0.03, 50, st)))
t = time.perf_counter()
for _ in range(5):
    s = (batched(s) if form == "batched" else pia_opt.pia_chunk(s, sim, task, x0s, p.horizon, 50, 0.03, noise))[0]
    jax.block_until_ready(s)
print(f"{time.perf_counter() - t:.1f}")
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--restarts", type=int, default=64)
    ap.add_argument("--timeout", type=float, default=120.0)
    args = ap.parse_args(argv)
    for form in ("batched", "lax.map"):
        t = time.perf_counter()
        try:
            r = subprocess.run([sys.executable, "-c", CHILD, form, str(args.restarts)], capture_output=True,
                               text=True, timeout=args.timeout, check=False)
            out = f"finished, 250 Adam steps in {r.stdout.strip()} s" if r.returncode == 0 else \
                f"failed (exit {r.returncode}): {r.stderr.strip().splitlines()[-1:]}"
        except subprocess.TimeoutExpired:
            out = f"WEDGED: no result after {time.perf_counter() - t:.0f} s (killed)"
        print(f"R = {args.restarts}, Cholesky {form:8s}: {out}", flush=True)


if __name__ == "__main__":
    main()
