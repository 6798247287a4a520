"""Would float32 make the re-planning search's simulated rollouts faster on this machine?

The search's cost is reverse-mode gradients of closed-loop rollouts (RK4 substeps, an RBF
policy) over restarts x simulated rollouts. This times that shape of program in float64 and
in float32 side by side: a cart-pole with a tether (the 50 N/m plant's equations, written out
here, not the package's model), 30 RBF centers, H = 40 steps of 5 substeps, 32 restarts x 16
rollouts, one compiled gradient, medians of ``--repeats`` after compilation.

    python benchmarks/float32_rollouts.py [--repeats 7]

Measured 2026-12-24 on the 2-core CPU, idle: 404.0 ms in float64 against 353.7 ms in float32
(0.88x). XLA's CPU loops over these small vectors gain little from the narrower type, less
than the run-to-run noise of a whole run here, so the package stays in float64
(``docs/timings.md``).
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)


def dynamics(x, u):
    p, v, th, w = x
    mc, mp, length, g, b, k = 0.5, 0.5, 0.5, 9.81, 0.1, 50.0
    s, c = jnp.sin(th), jnp.cos(th)
    den = 4 * (mc + mp) - 3 * mp * c ** 2
    a = (2 * mp * length * w ** 2 * s + 3 * mp * g * s * c + 4 * u - 4 * b * v - 4 * k * p) / den
    alpha = (-3 * mp * length * w ** 2 * s * c - 6 * (mc + mp) * g * s - 6 * (u - b * v) * c) / (length * den)
    return jnp.stack([v, a, w, alpha])


def rk4(x, u, dt=0.02):
    k1 = dynamics(x, u)
    k2 = dynamics(x + dt / 2 * k1, u)
    k3 = dynamics(x + dt / 2 * k2, u)
    k4 = dynamics(x + dt * k3, u)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def rollout_cost(pi, x0, noise):
    centers, weights, inv_l2 = pi
    goal = jnp.array([0.0, 0.0, np.pi, 0.0], x0.dtype)

    def one(x, w):
        z = (x + w)[None, :] - centers
        u = 15 * jnp.tanh(jnp.sum(weights * jnp.exp(-0.5 * jnp.sum(z ** 2 * inv_l2, 1))))
        for _ in range(5):
            x = rk4(x, u)
        return x, 1 - jnp.exp(-0.5 * jnp.sum((x - goal) ** 2 / 0.25))

    return jnp.sum(jax.lax.scan(one, x0, noise)[1])


def loss(pis, x0s, noise):
    per_restart = jax.vmap(lambda pi: jnp.mean(jax.vmap(rollout_cost, (None, 0, 0))(pi, x0s, noise)))
    return jnp.sum(per_restart(pis))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    R, S, H = 32, 16, 40
    for dtype in (jnp.float64, jnp.float32):
        k = jax.random.PRNGKey(0)
        pis = (jax.random.normal(k, (R, 30, 4), dtype), jax.random.normal(k, (R, 30), dtype),
               jnp.ones((R, 1, 4), dtype))
        x0s, noise = 0.05 * jax.random.normal(k, (S, 4), dtype), 0.01 * jax.random.normal(k, (S, H, 4), dtype)
        grad = jax.jit(jax.grad(loss))
        jax.block_until_ready(grad(pis, x0s, noise))
        times = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            jax.block_until_ready(grad(pis, x0s, noise))
            times.append(time.perf_counter() - t)
        print(f"{jnp.dtype(dtype).name}: {1e3 * np.median(times):.1f} ms per gradient of {R} restarts x {S} "
              f"rollouts x {H} steps (median of {args.repeats})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
