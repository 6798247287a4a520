"""Host data onto the device without a compiled program.

In this JAX (0.10), ``jnp.asarray`` of a numpy array stages it through a small jitted copy,
one XLA program per shape: 15-25 ms each on a first run, 4-5 ms each from the persistent
cache, and a pendulum run made 87 of them (``docs/timings.md``). ``jax.device_put`` makes
the same device array with no program. Host code that turns numpy data into device arrays
uses :func:`device`; code inside traced functions keeps ``jnp``.
"""
from __future__ import annotations

import jax
import numpy as np


def device(a, dtype=None) -> jax.Array:
    """``a`` (numpy, a list, a number or a device array) as a device array, float64 for floats
    unless ``dtype`` says otherwise."""
    if isinstance(a, jax.Array) and (dtype is None or a.dtype == dtype):
        return a
    return jax.device_put(np.asarray(a, dtype=dtype))


def tree(t):
    """:func:`device` on every leaf of a pytree."""
    return jax.tree.map(device, t)
