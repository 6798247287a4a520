"""pirem: Policy Improvement with REsidual Model learning (PI-REM) on MuJoCo and JAX.

Importing the package switches JAX to 64-bit floats: the GP and moment-matching
path relies on Cholesky factorisations that are not reliable in float32.
Nothing else happens at import: the command-line entry points turn on JAX's
persistent compilation cache (:mod:`pirem.jax_cache`).

It sets ``OPENBLAS_NUM_THREADS=1`` unless the environment already sets it, before
NumPy, SciPy or JAX load OpenBLAS. JAX's CPU LAPACK calls (every Cholesky factor)
go through SciPy's OpenBLAS, whose worker threads spin while they wait: with two
processes on this 2-core machine, a cart-pole J + gradient took 5.1 s instead of
0.11 s (``docs/results.md``, "Compute"). Import pirem before NumPy, or set the
variable yourself, for the setting to take effect.
"""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# XLA's CPU runtime can wedge (every worker parked on a futex, the process idle forever) on a
# batched LAPACK call inside a compiled loop: jaxlib 0.10 splits the batch over its thread pool
# and waits for it (jax::ParallelBatchMap). The flag below does not prevent that (wedges were
# seen with it, and benchmarks/lapack_wedge.py reproduces one with either setting); what does is
# keeping such calls unbatched: lax.map over the GP outputs (gp.fit, gp.posterior) and over the
# pi^a search's restarts (pirem.pia_opt.restart_returns). Single-threaded Eigen stays the default as it
# measured no slower here (J + gradient at n = 160: 41.6 ms against 49.1 ms multi-threaded).
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"
