"""The floor under PILCO's J + gradient on this CPU: ``python benchmarks/exp_floor.py [--repeats 200]``.

Issue 6 asks for one expected return and gradient in <= 16 ms at the GPflow peer's sizes
(n = 160 GP points, E = 3 outputs, D = 4 inputs, H = 40 steps). Nearly all of the work that
grows with n is the float64 exp of the E (E + 1) / 2 = 6 matrices Q^{ab} (n x n, eq. 11; in
``moments.quadratic_exp_sum``), once per step: 6 x 160^2 x 40 = 6.1 M exps per J + gradient.
This script measures, in two child processes, one pinned to a single core
(``os.sched_setaffinity``) and one on every core:

(a) XLA's float64 exp rate: ``jnp.exp`` of a (6, n, n) array, and the same under the row sums
    of W o exp(.) that the VJP's forward pass takes, for n = 160 and 320;
(b) the cost per J + gradient that does not grow with n: J + gradient at n = 10 (the policy's
    own moment matching, the small Cholesky factors, the cost, XLA's per-op runtime);
(c) J + gradient itself at n = 160 and 320 (``bench.bench_pilco``, full GP);
(d) issue 21's float32 exp: the same exp and row sums with the exp taken in float32 (cast in,
    the result cast back, the products and sums in float64);

and prints floor = (b) + H x (a) next to (c) and the target. The floor leaves out all the
other n-dependent work (the exponent's product, the reductions, G V), so the real time is
above it. It is a floor for this implementation on XLA's exp, not for every possible
program. Writes ``runs/bench/exp_floor.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

H, PAIRS = 40, 6          # the peer's horizon; E (E + 1) / 2 output pairs for E = 3
SIZES = (160, 320)
TARGET_MS = {160: 16.0, 320: 50.0}


def child(cores: str, repeats: int) -> dict:
    if cores == "1":
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    import bench  # benchmarks/bench.py, beside this script
    import jax
    import jax.numpy as jnp

    import pirem  # noqa: F401  (float64)

    out = {"cores": len(os.sched_getaffinity(0)), "exp_ns": {}, "exp_rowsum_ns": {}, "exp32_ns": {},
           "exp32_rowsum_ns": {}, "jgrad_ms": {}}
    exp = jax.jit(jnp.exp)
    rowsum = jax.jit(lambda x, w: jnp.sum(w * jnp.exp(x), axis=2))
    # issue 21, item 3: the exp in float32, the products and sums in float64
    exp32 = jax.jit(lambda x: jnp.exp(x.astype(jnp.float32)).astype(jnp.float64))
    rowsum32 = jax.jit(lambda x, w: jnp.sum(w * jnp.exp(x.astype(jnp.float32)).astype(jnp.float64), axis=2))
    for n in SIZES:
        x = 3.0 * jax.random.normal(jax.random.PRNGKey(0), (PAIRS, n, n)) - 2.0
        w = jax.random.normal(jax.random.PRNGKey(1), (PAIRS, n, n))
        out["exp_ns"][n] = 1e9 * bench._time(lambda: exp(x), repeats)[0] / x.size
        out["exp_rowsum_ns"][n] = 1e9 * bench._time(lambda: rowsum(x, w), repeats)[0] / x.size
        out["exp32_ns"][n] = 1e9 * bench._time(lambda: exp32(x), repeats)[0] / x.size
        out["exp32_rowsum_ns"][n] = 1e9 * bench._time(lambda: rowsum32(x, w), repeats)[0] / x.size
    for n in (10,) + SIZES:
        out["jgrad_ms"][n] = 1e3 * bench.bench_pilco(n, max(5, repeats // 10))[0]
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=200)
    p.add_argument("--child", choices=("1", "all"))
    args = p.parse_args(argv)
    if args.child:
        print("RESULT " + json.dumps(child(args.child, args.repeats)))
        return 0
    results = []
    for cores in ("1", "all"):
        proc = subprocess.run([sys.executable, __file__, "--child", cores, "--repeats", str(args.repeats)],
                              capture_output=True, text=True, check=True)
        line = [s for s in proc.stdout.splitlines() if s.startswith("RESULT ")][-1]
        results.append(json.loads(line[len("RESULT "):]))
    print(f"{'cores':>5} {'n':>4} {'exp ns/el':>9} {'in row sum':>10} {'f32 exp':>7} {'in row sum':>10} "
          f"{'exps/J+grad':>11} {'exp ms':>7} {'fixed ms':>8} {'floor ms':>8} {'J+grad ms':>9} {'target ms':>9}")
    for r in results:
        fixed = r["jgrad_ms"]["10"]
        r["floor_ms"] = {}
        for n in SIZES:
            k = str(n)
            exps = PAIRS * n * n * H
            exp_ms = exps * r["exp_ns"][k] / 1e6
            r["floor_ms"][k] = fixed + exp_ms
            print(f"{r['cores']:>5} {n:>4} {r['exp_ns'][k]:>9.2f} {r['exp_rowsum_ns'][k]:>10.2f} "
                  f"{r['exp32_ns'][k]:>7.2f} {r['exp32_rowsum_ns'][k]:>10.2f} {exps / 1e6:>10.1f}M "
                  f"{exp_ms:>7.1f} {fixed:>8.1f} {fixed + exp_ms:>8.1f} {r['jgrad_ms'][k]:>9.1f} {TARGET_MS[n]:>9.1f}")
    os.makedirs(os.path.join("runs", "bench"), exist_ok=True)
    path = os.path.join("runs", "bench", "exp_floor.json")
    with open(path, "w") as f:
        json.dump({"H": H, "pairs": PAIRS, "results": results}, f, indent=2)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
