r"""The RBF policy of eq. (9), squashed into :math:`[-u_{max}, u_{max}]`.

The pre-squash policy is the mean of a GP with learnable pseudo-inputs
(centers) :math:`C`, lengthscales :math:`\Lambda_\pi` and pseudo-targets :math:`y_\pi`:

.. math:: \tilde\pi(x) = k(x, C)(K_{CC} + \sigma_\pi^2 I)^{-1} y_\pi,

with unit signal variance and :math:`\sigma_\pi = 0.01` (as in PILCO). The paper's
squashing function is :math:`\sigma(a) = u_{max}(9\sin a + \sin 3a)/8`, whose
moments under a Gaussian :math:`a` are closed form since
:math:`E[\sin ka] = e^{-k^2 s/2}\sin k\mu`, :math:`E[\cos ka] = e^{-k^2 s/2}\cos k\mu`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from pirem import gp
from pirem.moments import gp_moments
from pirem.types import GPPosterior, PolicyParams

POLICY_NOISE_STD = 0.01


def as_posterior(params: PolicyParams) -> GPPosterior:
    """The policy as a one-output GP posterior (for moment matching)."""
    ls = jnp.exp(params.log_lengthscale)
    M = params.centers.shape[0]
    K = gp.gram(params.centers, params.centers, ls, 1.0) + POLICY_NOISE_STD**2 * jnp.eye(M)
    L = gp.safe_cholesky(K)
    beta = jax.scipy.linalg.cho_solve((L, True), params.targets)
    return GPPosterior(params.centers, beta[None, :], jnp.zeros((1, M, M)), ls[None, :], jnp.ones(1))


def posterior_form(pi) -> GPPosterior:
    """A policy given by its parameters or in its posterior form (:func:`as_posterior`), in the
    latter: so that one prediction takes either, and many policies' Cholesky factors can be
    formed one at a time outside it (:func:`pirem.optim.restart_values`)."""
    return as_posterior(pi) if isinstance(pi, PolicyParams) else pi


def controller(params: PolicyParams, u_max):
    """pi as a controller for MuJoCo loops: measured state (d,) -> control (a float), compiled once."""
    pi = as_posterior(params)
    act = jax.jit(lambda x: action(pi, x, u_max))
    return lambda x: float(act(jnp.asarray(x)))


def squash(a, u_max):
    """sigma(a) = u_max (9 sin a + sin 3a) / 8, elementwise."""
    return u_max * (9.0 * jnp.sin(a) + jnp.sin(3.0 * a)) / 8.0


def squash_moments(mu, s, u_max):
    """Mean, variance and cov(a, u) of u = squash(a), a ~ N(mu, s) (scalars). Exact."""
    e = lambda k: jnp.exp(-0.5 * k**2 * s)  # noqa: E731
    mean = u_max / 8.0 * (9.0 * e(1) * jnp.sin(mu) + e(3) * jnp.sin(3 * mu))
    # E[sin^2 a], E[sin a sin 3a], E[sin^2 3a] from product-to-sum identities.
    ss11 = 0.5 * (1.0 - e(2) * jnp.cos(2 * mu))
    ss13 = 0.5 * (e(2) * jnp.cos(2 * mu) - e(4) * jnp.cos(4 * mu))
    ss33 = 0.5 * (1.0 - e(6) * jnp.cos(6 * mu))
    second = (u_max / 8.0) ** 2 * (81.0 * ss11 + 18.0 * ss13 + ss33)
    var = jnp.maximum(second - mean**2, 0.0)
    # Stein's lemma: cov(a, g(a)) = s E[g'(a)].
    cov_au = s * u_max / 8.0 * (9.0 * e(1) * jnp.cos(mu) + 3.0 * e(3) * jnp.cos(3 * mu))
    return mean, var, cov_au


def action(post: GPPosterior, x, u_max):
    """u = pi(x) for one deterministic state, given ``as_posterior(params)``
    (computed once per parameter value, outside any loop over time). x: (d,) -> ()."""
    k = jax.vmap(gp.se_kernel, in_axes=(None, 0, None, None))(x, post.X, post.lengthscale[0], 1.0)
    return squash(k @ post.beta[0], u_max)


def action_moments(post: GPPosterior, m, S, u_max):
    """Moments of u = pi(x), x ~ N(m, S), given ``as_posterior(params)``:
    mean (), var (), cov(x, u) (d,).

    The RBF output's moments are exact; the squashing is applied to a Gaussian
    fit of them, and cov(x, u) = cov(x, a) cov(a, u) / var(a) assumes (x, a)
    jointly Gaussian (as in PILCO)."""
    mean_a, var_a, io_a = gp_moments(post, m, S, latent=False)
    mu, s = mean_a[0], jnp.maximum(var_a[0, 0], 1e-12)
    mean_u, var_u, cov_au = squash_moments(mu, s, u_max)
    return mean_u, var_u, io_a[:, 0] * cov_au / s


def init_params(key, start, spread, n_basis: int) -> PolicyParams:
    """Random policy: centers ~ N(start, diag(spread^2)), small random targets,
    lengthscales equal to the spread. start, spread: (d,)."""
    k1, k2 = jax.random.split(key)
    d = start.shape[0]
    centers = start[None, :] + spread[None, :] * jax.random.normal(k1, (n_basis, d))
    targets = 0.1 * jax.random.normal(k2, (n_basis,))
    return PolicyParams(centers, jnp.log(spread), targets)
