"""``python benchmarks/bench.py [--quick]``: how fast the policy search's inner loop is.

Times, as medians over repeats after compilation (compile time reported apart):

(a) PILCO's expected return and its gradient at the GPflow peer's sizes (issue 6:
    n = 160 and 320 GP points, E = 3 outputs, D = 4 inputs, H = 40 steps, 30 RBF
    basis functions; random data), with the full GP and with the sparse GP (FITC, 128
    inducing inputs) that train.py uses past ``gp.max_points`` = 128;
(b) the same for PI-REM's residual model at each shipped plant's sizes (n = the
    128-point cap, the plant's horizon and dimensions);
(c) one GP hyperparameter fit (100 L-BFGS steps) at n = 128 and 256, in one program and
    spread over the CPU's threads (``gp.fit_parallel``, what train.py uses);
(d) one full policy optimisation: 50 and 300 Adam steps at the peer's sizes (n = 160);
(e) a scaling sweep over n (40 ... 1000; full GP, and FITC past 128) and H (10 ... 160);
and the machine's dense matmul rate and float64 exp rate, for scale, next to the rate the
moment matching achieves (counting the issue's ~4 E^2 n^2 D H flops per J + gradient). Only
what it measured: absolute times, no ratio against another implementation's figures (those
come from another run, on another day; docs/results.md keeps the side-by-side measurement).
Prints a table and writes ``runs/bench/bench.json`` and ``runs/bench/scaling.png``.
``--quick``: fewer repeats, n = 160 only, no sweep. ``--objective``: (a) and (b) only, the rows
to run side by side with another commit (the policies are drawn by this script, the same at
every commit since it was added).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import pirem  # noqa: F401  (float64)
from pirem import gp, learn, plant as plants
from pirem.predict import Nominal, expected_return, expected_return_state
from pirem.types import Gaussian, GPPosterior, PolicyParams


def random_posterior(key, n: int, D: int, E: int) -> GPPosterior:
    """A well-conditioned GP posterior on random data: what J + grad costs does not depend on
    the values, only on the sizes."""
    k1, k2 = jax.random.split(key)
    X = jax.random.normal(k1, (n, D))
    Y = jnp.sin(X[:, :E]) + 0.01 * jax.random.normal(k2, (n, E))
    data = gp.make_data(X, Y, n)
    params = gp.init_params(data)
    return gp.posterior(data, params)


def _time(fn, repeats: int):
    t = time.perf_counter()
    jax.block_until_ready(fn())
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return statistics.median(times), compile_s


SPARSE_M = 128   # inducing inputs past the cap (train.py: gp.max_points)


def sparse_random_posterior(key, n: int, D: int, E: int, m: int = SPARSE_M):
    """FITC over n random points with m of them (evenly spaced) as inducing inputs, as
    train.py builds it past gp.max_points. Returns the posterior and its build time (s)."""
    k1, k2 = jax.random.split(key)
    X = jax.random.normal(k1, (n, D))
    Y = jnp.sin(X[:, :E]) + 0.01 * jax.random.normal(k2, (n, E))
    data = gp.make_data(X, Y, n)
    idx = jnp.round(jnp.linspace(0, n - 1, m)).astype(int)
    Z = gp.make_data(X[idx], Y[idx], m)
    params = gp.init_params(Z)
    jax.block_until_ready(gp.sparse_posterior(data, Z, params))
    t = time.perf_counter()
    post = jax.block_until_ready(gp.sparse_posterior(data, Z, params))
    return post, time.perf_counter() - t


def peer_flops(n: int, H: int = 40, E: int = 3, D: int = 4) -> float:
    """The issue's count for one J + gradient: ~4 E^2 n^2 D per step (150 MFLOP at n = 160)."""
    return 4.0 * E**2 * n**2 * D * H


def fixed_policy(d: int, n_basis: int = 30, seed: int = 1234) -> PolicyParams:
    """A policy drawn by this script itself, from a fixed numpy generator (centers ~ N(0, I),
    targets ~ 0.1 N(0, 1), unit lengthscales): the same inputs at every commit, so that two
    commits' timings compare on the same numbers (``policy.init_params`` draws differently since
    395cdc0)."""
    rng = np.random.default_rng(seed)
    return PolicyParams(jnp.asarray(rng.standard_normal((n_basis, d))), jnp.zeros(d),
                        jnp.asarray(0.1 * rng.standard_normal((n_basis, 1))))


def bench_pilco(n: int, repeats: int, H: int = 40, d: int = 3, n_basis: int = 30, sparse: bool = False):
    key = jax.random.PRNGKey(n)
    post = sparse_random_posterior(key, n, d + 1, d)[0] if sparse else random_posterior(key, n, d + 1, d)
    x0 = Gaussian(jnp.zeros(d), 0.01 * jnp.eye(d))
    params = fixed_policy(d, n_basis)
    goal, width, u_max = jnp.ones(d), jnp.asarray(0.5), jnp.asarray(2.0)
    f = jax.jit(jax.value_and_grad(lambda p: expected_return_state(p, post, x0, goal, width, u_max, H)))
    return _time(lambda: f(params), repeats)


def bench_pirem(path: str, n: int, repeats: int):
    p = plants.load(path)
    d, H = len(p.state_names), p.horizon
    key = jax.random.PRNGKey(0)
    D = 2 * (d + 1)                       # residual GP input: (x^a, u^a, Delta x, Delta u)
    post = random_posterior(key, n, D, d)
    xa = jnp.zeros((H + 1, d))
    ua = jnp.zeros((H, 1))               # one actuator
    nominal = Nominal(xa, ua)
    params = fixed_policy(d, 30)
    dx0 = Gaussian(jnp.zeros(d), 1e-4 * jnp.eye(d))
    goal, width, u_max = jnp.asarray(p.task.goal), jnp.asarray(p.task.cost_width), jnp.asarray(p.task.u_max)
    f = jax.jit(jax.value_and_grad(lambda q: expected_return(q, post, nominal, dx0, goal, width, u_max)))
    return _time(lambda: f(params), repeats), (n, D, d, H)


def bench_policy_opt(n: int, iters: int, repeats: int, H: int = 40, d: int = 3, n_basis: int = 30):
    """One whole policy optimisation as train.py runs it (Adam in compiled chunks of 50 steps,
    best-keeping) at the peer's sizes."""
    key = jax.random.PRNGKey(n)
    post = random_posterior(key, n, d + 1, d)
    x0 = Gaussian(jnp.zeros(d), 0.01 * jnp.eye(d))
    params = fixed_policy(d, n_basis)
    # the goal at the start state, so the expected return is not saturated and the optimisation
    # runs exactly ``iters`` steps (a saturated one adds train.py's 3 annealing stages)
    task = learn.TaskArrays(jnp.zeros(d), jnp.zeros(d), jnp.asarray(0.5), jnp.asarray(2.0))
    return _time(lambda: learn.improve_policy_pilco(params, post, x0, task, H, iters=iters, lr=0.01,
                                                    progress=False)[0], repeats)


def sweep(repeats: int):
    """(e): J + gradient against n (full GP; FITC with 128 inducing inputs past 128) at H = 40,
    and against H at n = 160."""
    rows = []
    for n in (40, 80, 160, 320, 640, 1000):
        t, c = bench_pilco(n, repeats)
        rows.append({"sweep": "n", "n": n, "H": 40, "gp": "full", "median_s": t, "compile_s": c})
        print(f"  sweep n={n:5d} H=40  full GP : {1e3 * t:8.1f} ms", flush=True)
        if n > SPARSE_M:
            t, c = bench_pilco(n, repeats, sparse=True)
            build = sparse_random_posterior(jax.random.PRNGKey(n), n, 4, 3)[1]
            rows.append({"sweep": "n", "n": n, "H": 40, "gp": "fitc", "m": SPARSE_M, "median_s": t,
                         "compile_s": c, "posterior_build_s": build})
            print(f"  sweep n={n:5d} H=40  FITC m={SPARSE_M}: {1e3 * t:8.1f} ms (posterior build "
                  f"{1e3 * build:.1f} ms, once per rollout)", flush=True)
    for H in (10, 20, 40, 80, 160):
        t, c = bench_pilco(160, repeats, H=H)
        rows.append({"sweep": "H", "n": 160, "H": H, "gp": "full", "median_s": t, "compile_s": c})
        print(f"  sweep n=  160 H={H:<3d} full GP : {1e3 * t:8.1f} ms", flush=True)
    return rows


def plot_sweep(rows, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for gp_kind, style in (("full", "o-"), ("fitc", "s--")):
        r = [x for x in rows if x["sweep"] == "n" and x["gp"] == gp_kind]
        if r:
            a.loglog([x["n"] for x in r], [1e3 * x["median_s"] for x in r], style,
                     label="full GP" if gp_kind == "full" else f"FITC, {SPARSE_M} inducing")
    a.set_xlabel("GP points n"); a.set_ylabel("J + gradient [ms]"); a.set_title("H = 40, E = 3, D = 4")
    a.legend(fontsize=8); a.grid(True, which="both", alpha=0.3)
    r = [x for x in rows if x["sweep"] == "H"]
    b.loglog([x["H"] for x in r], [1e3 * x["median_s"] for x in r], "o-", label="full GP, n = 160")
    b.set_xlabel("horizon H [steps]"); b.set_ylabel("J + gradient [ms]"); b.set_title("n = 160")
    b.legend(fontsize=8); b.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def bench_gp_fit(n: int, repeats: int, D: int = 4, E: int = 3, parallel: bool = False):
    """(c): gp.fit (the outputs one after another, in one program) or gp.fit_parallel (one output
    per call over the CPU's threads, what train.py uses)."""
    key = jax.random.PRNGKey(7)
    X = jax.random.normal(key, (n, D))
    Y = jnp.sin(X[:, :E])
    data = gp.make_data(X, Y, n)
    fit = gp.fit_parallel if parallel else gp.fit
    return _time(lambda: fit(data, steps=100), repeats)


def exp_rate(n: int = 6_100_000, repeats: int = 5) -> float:
    """float64 exp per second (XLA, jitted) on n entries: the size of the Q^{ab} entries of one
    PILCO J at n = 160 (benchmarks/exp_floor.py)."""
    a = jnp.linspace(-5.0, 0.0, n)
    f = jax.jit(lambda x: jnp.exp(x).sum())
    t, _ = _time(lambda: f(a), repeats)
    return n / t


def matmul_gflops(size: int = 1024, repeats: int = 5) -> float:
    a = jnp.ones((size, size))
    f = jax.jit(lambda x: x @ x)
    t, _ = _time(lambda: f(a), repeats)
    return 2 * size ** 3 / t / 1e9


def main(argv=None):
    p = argparse.ArgumentParser(prog="python benchmarks/bench.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--repeats", type=int, default=None)
    p.add_argument("--objective", action="store_true",
                   help="only the expected return + gradient rows ((a), (b)): to compare commits side by side")
    args = p.parse_args(argv)
    rep = args.repeats or (3 if args.quick else 7)
    out = {"device": str(jax.devices()[0]), "cpus": os.cpu_count(), "repeats": rep}
    out["matmul_gflops"] = matmul_gflops()
    out["exp_per_s"] = exp_rate()
    print(f"dense float64 matmul 1024^3: {out['matmul_gflops']:.1f} GFLOP/s; float64 exp: "
          f"{out['exp_per_s'] / 1e6:.0f} M/s ({out['device']})")
    rows = []
    for n in ((160,) if args.quick else (160, 320)):
        t, c = bench_pilco(n, rep)
        gfl = peer_flops(n) / t / 1e9
        rows.append({"what": "PILCO J+grad (peer sizes)", "n": n, "E": 3, "D": 4, "H": 40, "gp": "full",
                     "median_s": t, "compile_s": c, "gflops_issue_count": gfl})
        print(f"PILCO J+grad  n={n:4d} E=3 D=4 H=40 full GP: {1e3 * t:8.1f} ms  (compile {c:.1f} s; "
              f"{gfl:.1f} GFLOP/s by the issue's count)")
        if n > SPARSE_M:
            t, c = bench_pilco(n, rep, sparse=True)
            rows.append({"what": "PILCO J+grad (peer sizes)", "n": n, "E": 3, "D": 4, "H": 40, "gp": "fitc",
                         "m": SPARSE_M, "median_s": t, "compile_s": c})
            print(f"PILCO J+grad  n={n:4d} E=3 D=4 H=40 FITC m={SPARSE_M}: {1e3 * t:6.1f} ms  "
                  f"(compile {c:.1f} s)")
    plants_ = [] if args.quick else ["models/pendulum_wall.xml", "models/cartpole_spring.xml",
                                     "models/cartpole_spring_120.xml"]
    for path in plants_:
        (t, c), (n, D, d, H) = bench_pirem(path, 128, rep)
        rows.append({"what": f"PI-REM J+grad {os.path.basename(path)}", "n": n, "E": d, "D": D, "H": H,
                     "median_s": t, "compile_s": c})
        print(f"PI-REM J+grad {os.path.basename(path):26s} n={n} E={d} D={D} H={H}: {1e3 * t:8.1f} ms "
              f"(compile {c:.1f} s)")
    for n in (() if args.objective else (128,) if args.quick else (128, 256)):
        for parallel in (False, True):
            t, c = bench_gp_fit(n, max(1, rep // 2), parallel=parallel)
            how = f"fit_parallel, {os.cpu_count()} threads" if parallel else "fit, one program"
            rows.append({"what": f"GP fit, 100 L-BFGS steps ({how})", "n": n, "E": 3, "D": 4, "median_s": t,
                         "compile_s": c})
            print(f"GP fit        n={n:4d} E=3 D=4, 100 steps, {how}: {t:8.2f} s   (compile {c:.1f} s)")
    for iters in (() if args.objective else (50,) if args.quick else (50, 300)):
        t, c = bench_policy_opt(160, iters, max(1, rep // 3))
        rows.append({"what": f"policy optimisation, {iters} Adam steps", "n": 160, "E": 3, "D": 4, "H": 40,
                     "median_s": t, "compile_s": c})
        print(f"policy opt    n= 160 E=3 D=4 H=40, {iters} steps: {t:8.2f} s   (first call, with compilation, "
              f"{c:.1f} s)")
    out["rows"] = rows
    os.makedirs(os.path.join("runs", "bench"), exist_ok=True)
    if not (args.quick or args.objective):
        print("scaling sweep (J + gradient):")
        out["sweep"] = sweep(max(1, rep // 2))
        plot_sweep(out["sweep"], os.path.join("runs", "bench", "scaling.png"))
        print("wrote runs/bench/scaling.png")
    with open(os.path.join("runs", "bench", "bench.json"), "w") as f:
        json.dump(out, f, indent=2)
    print("wrote runs/bench/bench.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
