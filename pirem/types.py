"""Small pytrees shared across the numerics."""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


class Gaussian(NamedTuple):
    """A Gaussian N(mean, cov). mean: (D,), cov: (D, D)."""

    mean: jnp.ndarray
    cov: jnp.ndarray


class GPData(NamedTuple):
    """A fixed-capacity GP training set.

    X: (N_cap, D) inputs, Y: (N_cap, E) targets, mask: (N_cap,) 1.0 for a real
    point, 0.0 for padding. Padding keeps every array the same shape as data
    grows, so jit-compiled code is reused from one rollout to the next.
    """

    X: jnp.ndarray
    Y: jnp.ndarray
    mask: jnp.ndarray


class GPParams(NamedTuple):
    """SE-ARD hyperparameters of E independent output GPs, in log space.

    log_lengthscale: (E, D), log_signal_std: (E,), log_noise_std: (E,).
    """

    log_lengthscale: jnp.ndarray
    log_signal_std: jnp.ndarray
    log_noise_std: jnp.ndarray


class GPPosterior(NamedTuple):
    """What moment matching needs of a fitted GP (eq. 8 of the paper).

    X: (N, D) training inputs, beta: (E, N) = (K + s_n^2 I)^-1 y per output,
    iK: (E, N, N) = (K + s_n^2 I)^-1 with padding rows/cols zeroed,
    lengthscale: (E, D), signal_var: (E,).
    """

    X: jnp.ndarray
    beta: jnp.ndarray
    iK: jnp.ndarray
    lengthscale: jnp.ndarray
    signal_var: jnp.ndarray


class PolicyParams(NamedTuple):
    """RBF policy of eq. (9): the mean of a GP with learnable pseudo-data.

    centers: (M, d), log_lengthscale: (d,), targets: (M, n_u): one column per actuator.
    """

    centers: jnp.ndarray
    log_lengthscale: jnp.ndarray
    targets: jnp.ndarray


class TaskArrays(NamedTuple):
    """What the optimisers need of the task, as arrays (a pytree, traced)."""

    start: jnp.ndarray
    goal: jnp.ndarray
    width: jnp.ndarray
    u_max: jnp.ndarray                 # (n_u,)
    bound: jnp.ndarray | None = None   # (d,) |x| bounds for the pi^a search (inf: none)
