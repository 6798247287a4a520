"""JAX's persistent compilation cache, turned on by the command-line entry points (never at import).

``~/.cache/pirem/jax``, or ``$PIREM_JAX_CACHE``; set it to ``off`` to disable. A second run
of the same plant then skips most of the XLA compilation that dominates a cold start.
"""
from __future__ import annotations

import os

import jax


def enable() -> str | None:
    """Turn the cache on (unless ``PIREM_JAX_CACHE=off``); the directory, or None."""
    cache = os.environ.get("PIREM_JAX_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "pirem", "jax"))
    if cache.lower() == "off":
        return None
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return cache
