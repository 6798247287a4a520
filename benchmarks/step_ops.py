"""``python benchmarks/step_ops.py [--n 10 160]``: what one horizon step of PILCO's J + gradient
executes, read from XLA's compiled program (issue 21, item 2): per ``while`` body (the forward
scan over the horizon and its backward pass), the operations run per step by kind, and the
LAPACK calls among them. A static count, so it needs no idle machine; divide the per-step fixed
time (``benchmarks/exp_floor.py``) by it for the cost per operation."""
from __future__ import annotations

import argparse
import collections
import re

import jax
import jax.numpy as jnp
from bench import random_posterior  # benchmarks/bench.py, beside this script

import pirem  # noqa: F401  (float64)
from pirem import policy
from pirem.predict import expected_return_state
from pirem.types import Gaussian

PLUMBING = ("parameter", "get-tuple-element", "tuple", "constant", "bitcast")


def compiled_text(n: int, d: int = 3, H: int = 40, n_basis: int = 30) -> str:
    key = jax.random.PRNGKey(n)
    post = random_posterior(key, n, d + 1, d)
    x0 = Gaussian(jnp.zeros(d), 0.01 * jnp.eye(d))
    params = policy.init_params(jax.random.fold_in(key, 1), jnp.zeros(d), jnp.ones(d), n_basis)
    goal, width, u_max = jnp.ones(d), jnp.asarray(0.5), jnp.asarray(2.0)
    f = jax.jit(jax.value_and_grad(lambda p: expected_return_state(p, post, x0, goal, width, u_max, H)))
    return f.lower(params).compile().as_text()


def loop_bodies(text: str) -> dict[str, collections.Counter]:
    comps, cur = {}, None
    for line in text.splitlines():
        m = re.match(r"^(ENTRY )?%?([\w.\-]+) \(.*\{$", line)
        if m:
            cur = m.group(2)
            comps[cur] = []
        elif line.startswith("}"):
            cur = None
        elif cur:
            comps[cur].append(line)
    out = {}
    for lines in list(comps.values()):
        for ln in lines:
            m = re.search(r"while\(.*body=%?([\w.\-]+)", ln)
            if m:
                ops = collections.Counter()
                for b in comps[m.group(1)]:
                    k = re.search(r"= [^ ]+ ([a-z][\w\-]*)\(", b)
                    if k and k.group(1) not in PLUMBING + ("custom-call",):
                        ops[k.group(1)] += 1
                    c = re.search(r'custom_call_target="([^"]+)"', b)
                    if c:
                        ops[c.group(1)] += 1
                out[m.group(1)] = ops
    return out


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--n", type=int, nargs="+", default=[10, 160])
    for n in p.parse_args().n:
        bodies = loop_bodies(compiled_text(n))
        total = 0
        for k, (name, ops) in enumerate(bodies.items()):
            run = sum(ops.values())
            total += run
            lapack = {key: v for key, v in ops.items() if key.startswith("lapack")}
            print(f"n = {n:4d}, loop {k + 1} ({'forward' if k == 0 else 'backward'}): {run} operations per step "
                  f"({ops['fusion']} fusions, {ops['dot']} dots, {sum(lapack.values())} LAPACK calls: {lapack})")
        print(f"n = {n:4d}: {total} operations per horizon step in all")


if __name__ == "__main__":
    main()
