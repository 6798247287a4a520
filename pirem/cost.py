r"""The saturating cost of eq. (10) and its expectation under a Gaussian (eq. 12).

.. math:: c(x) = 1 - \exp\!\big(-\tfrac12 (x - x_g)^\top W (x - x_g)\big),
          \quad W = \mathrm{diag}(1/\sigma_c^2),

.. math:: E_{x\sim\mathcal N(m,S)}[c(x)] = 1 - |I + SW|^{-1/2}
          \exp\!\big(-\tfrac12 (m-x_g)^\top W^{1/2}(I + W^{1/2} S W^{1/2})^{-1} W^{1/2} (m-x_g)\big).

The paper uses one width :math:`\sigma_c` for every coordinate; ``width`` may
also be a vector, one width per state coordinate.
"""
from __future__ import annotations

import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve


def saturating_cost(x, goal, width):
    """c(x) for a deterministic state. x, goal: (d,), width: () or (d,)."""
    r = (x - goal) / width
    return 1.0 - jnp.exp(-0.5 * jnp.dot(r, r))


def expected_saturating_cost(m, S, goal, width):
    """E[c(x)] for x ~ N(m, S). m, goal: (d,), S: (d, d), width: () or (d,)."""
    d = m.shape[0]
    w_half = jnp.broadcast_to(1.0 / jnp.asarray(width, dtype=m.dtype), (d,))
    B = jnp.eye(d) + S * jnp.outer(w_half, w_half)
    cf = cho_factor(B, lower=True)
    r = (m - goal) * w_half
    logdet = 2.0 * jnp.sum(jnp.log(jnp.abs(jnp.diag(cf[0]))))
    return 1.0 - jnp.exp(-0.5 * logdet - 0.5 * r @ cho_solve(cf, r))
