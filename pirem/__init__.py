"""pirem: Policy Improvement with REsidual Model learning (PI-REM) on MuJoCo and JAX.

Importing the package switches JAX to 64-bit floats: the GP and moment-matching
path relies on Cholesky factorisations that are not reliable in float32.
It also turns on JAX's persistent compilation cache (``~/.cache/pirem/jax``,
or ``$PIREM_JAX_CACHE``; set it to ``off`` to disable), so a second run of the
same plant skips most of the XLA compilation that dominates a cold start.
"""
import os

import jax

jax.config.update("jax_enable_x64", True)

_cache = os.environ.get("PIREM_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "pirem", "jax"))
if _cache.lower() != "off":
    jax.config.update("jax_compilation_cache_dir", _cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

__version__ = "0.1.0"
