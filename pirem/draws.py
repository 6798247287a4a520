"""Random draws made on the host from a JAX PRNG key, by numpy.

The searches draw their random policies, start states, measurement noise and coefficient
draws outside their compiled programs. Drawn with ``jax.random`` there, each shape is one more
XLA program (threefry and the inverse error function, 0.3-0.45 s to compile on this 2-core
CPU; twelve of them were 4.1 s of a pendulum run's first compilation, ``docs/timings.md``).
numpy's PCG64, seeded by the key's words through its ``SeedSequence``, makes the same draws in
microseconds: the same key gives the same numbers, different keys independent ones. Keys are
still JAX keys (``jax.random.PRNGKey``, ``fold_in``), so callers derive them as before.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def generator(key) -> np.random.Generator:
    """numpy's default generator seeded by a concrete JAX key (raw ``uint32`` words or a typed
    key): one stream, drawn from in order."""
    if isinstance(key, jax.core.Tracer):
        raise TypeError("pirem.draws: a key inside a traced function; host-side draws need a concrete key")
    words = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return np.random.default_rng(np.asarray(words, dtype=np.uint32).ravel())


def normal(key, shape) -> np.ndarray:
    """Standard normal draws of ``shape``, float64."""
    return generator(key).standard_normal(shape)
