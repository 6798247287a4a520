r"""The RBF policy of eq. (9), squashed into :math:`[-u_{max}, u_{max}]`, one output per actuator.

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
import numpy as np

from pirem import draws, gp
from pirem.arrays import device
from pirem.moments import gp_moments
from pirem.types import GPPosterior, PolicyParams

POLICY_NOISE_STD = 0.01


def as_posterior(params: PolicyParams) -> GPPosterior:
    """The policy as a GP posterior with one output per actuator (for moment matching): the
    outputs share the centers and the lengthscales, and have their own pseudo-targets."""
    ls = jnp.exp(params.log_lengthscale)
    M, E = params.targets.shape
    K = gp.gram(params.centers, params.centers, ls, 1.0) + POLICY_NOISE_STD**2 * jnp.eye(M)
    L = gp.safe_cholesky(K)
    beta = jax.scipy.linalg.cho_solve((L, True), params.targets)         # (M, E)
    return GPPosterior(params.centers, beta.T, jnp.zeros((E, M, M)), jnp.broadcast_to(ls, (E, ls.shape[0])),
                       jnp.ones(E))


def posterior_form(pi) -> GPPosterior:
    """A policy given by its parameters or in its posterior form (:func:`as_posterior`), in the
    latter: so that one prediction takes either, and many policies' Cholesky factors can be
    formed one at a time outside it (:func:`pirem.optim.restart_values`)."""
    return as_posterior(pi) if isinstance(pi, PolicyParams) else pi


def controller(params: PolicyParams, u_max):
    """pi as a controller for MuJoCo loops: measured state (d,) -> controls (n_u,), one per
    actuator, compiled once."""
    pi, u_max = _as_posterior_jit(params), device(u_max, np.float64)
    return lambda x: np.asarray(_action_jit(pi, np.asarray(x, dtype=np.float64), u_max))


_as_posterior_jit = jax.jit(as_posterior)
_action_jit = jax.jit(lambda pi, x, u_max: action(pi, x, u_max))


def squash(a, u_max):
    """sigma(a) = u_max (9 sin a + sin 3a) / 8, elementwise."""
    return u_max * (9.0 * jnp.sin(a) + jnp.sin(3.0 * a)) / 8.0


def sin_moments(m, V):
    r"""Mean (K,), covariance (K, K) and :math:`E[\partial \sin z / \partial z]` (K,) of
    :math:`\sin z`, z ~ N(m, V) (K,): :math:`E[\sin z_i] = e^{-V_{ii}/2}\sin m_i` and, from
    :math:`\sin a \sin b = (\cos(a-b) - \cos(a+b))/2`,
    :math:`E[\sin z_i \sin z_j] = (e^{-(V_{ii}+V_{jj}-2V_{ij})/2}\cos(m_i-m_j)
    - e^{-(V_{ii}+V_{jj}+2V_{ij})/2}\cos(m_i+m_j))/2`. Exact."""
    v = jnp.diag(V)
    mean = jnp.exp(-0.5 * v) * jnp.sin(m)
    vs = v[:, None] + v[None, :]
    second = 0.5 * (jnp.exp(-0.5 * (vs - 2 * V)) * jnp.cos(m[:, None] - m[None, :])
                    - jnp.exp(-0.5 * (vs + 2 * V)) * jnp.cos(m[:, None] + m[None, :]))
    cov = second - jnp.outer(mean, mean)
    return mean, 0.5 * (cov + cov.T), jnp.exp(-0.5 * v) * jnp.cos(m)


def squash_moments(mu, S, u_max):
    """Mean (E,), covariance (E, E) and expected Jacobian E[du/da] (E, E) of u = squash(a),
    a ~ N(mu, S) (E,), u_max (E,). Exact: u = L sin(z) with z = (a, 3a) = A a and
    L = [9 I, I] diag(u_max) / 8, so :func:`sin_moments` of z gives them, and
    E[du/da] = L diag(E[cos z]) A. By Stein's lemma, cov(y, u) = cov(y, a) E[du/da]^T for any y
    jointly Gaussian with a (a itself included)."""
    E = mu.shape[0]
    A = jnp.concatenate([jnp.eye(E), 3.0 * jnp.eye(E)])                          # (2E, E)
    L = jnp.concatenate([9.0 * jnp.diag(u_max), jnp.diag(u_max)], axis=1) / 8.0   # (E, 2E)
    mean_s, cov_s, dcos = sin_moments(A @ mu, A @ S @ A.T)
    cov = L @ cov_s @ L.T
    return L @ mean_s, 0.5 * (cov + cov.T), (L * dcos[None, :]) @ A


def action(post: GPPosterior, x, u_max):
    """u = pi(x) for one deterministic state, given ``as_posterior(params)``
    (computed once per parameter value, outside any loop over time). x: (d,) -> (n_u,)."""
    k = jax.vmap(gp.se_kernel, in_axes=(None, 0, None, None))(x, post.X, post.lengthscale[0], 1.0)
    return squash(post.beta @ k, u_max)


def action_moments(post: GPPosterior, m, S, u_max):
    """Moments of u = pi(x), x ~ N(m, S), given ``as_posterior(params)``:
    mean (n_u,), cov (n_u, n_u), cov(x, u) (d, n_u).

    The RBF outputs' moments are exact; the squashing is applied to a Gaussian
    fit of them, and cov(x, u) = cov(x, a) E[du/da]^T assumes (x, a) jointly
    Gaussian (as in PILCO)."""
    mean_a, cov_a, io_a = gp_moments(post, m, S, latent=False)
    E = mean_a.shape[0]
    mean_u, cov_u, gain = squash_moments(mean_a, 0.5 * (cov_a + cov_a.T), jnp.broadcast_to(u_max, (E,)))
    return mean_u, cov_u, io_a @ gain.T


def init_params(key, start, spread, n_basis: int, n_u: int = 1, n: int | None = None) -> PolicyParams:
    """Random policy: centers ~ N(start, diag(spread^2)), small random targets (one column per
    actuator), lengthscales equal to the spread. start, spread: (d,). ``n``: n such policies
    stacked on axis 0. Drawn on the host from ``key`` (:mod:`pirem.draws`)."""
    rng = draws.generator(key)
    start, spread = np.asarray(start, dtype=np.float64), np.asarray(spread, dtype=np.float64)
    lead = () if n is None else (int(n),)
    centers = start + spread * rng.standard_normal(lead + (n_basis, start.shape[0]))
    targets = 0.1 * rng.standard_normal(lead + (n_basis, n_u))
    log_ls = np.broadcast_to(np.log(spread), lead + spread.shape)
    return PolicyParams(device(centers), device(log_ls), device(targets))


def perturbed(params: PolicyParams, key, k: int, spread: float) -> PolicyParams:
    """k starting points near one policy (a policy improvement's restarts, a re-plan's warm
    start), stacked on axis 0: ``params`` itself first, then k - 1 perturbations of it, each
    RBF center moved by ``spread`` times the policy's lengthscale and each pseudo-target by
    ``spread`` (in the pre-squash units of eq. 9, where the squashing spans its range over about
    pi/2), independent N(0, 1) draws from ``key`` (on the host, :mod:`pirem.draws`); the lengthscales
    are kept."""
    if key is None:
        raise ValueError("perturbed: k > 1 need a PRNG key")
    rng = draws.generator(key)
    centers, log_ls, targets = (np.asarray(a, dtype=np.float64) for a in params)
    moved_centers = centers + spread * np.exp(log_ls) * rng.standard_normal((k - 1,) + centers.shape)
    moved_targets = targets + spread * rng.standard_normal((k - 1,) + targets.shape)
    return PolicyParams(device(np.concatenate([centers[None], moved_centers])),
                        device(np.broadcast_to(log_ls, (k,) + log_ls.shape)),
                        device(np.concatenate([targets[None], moved_targets])))
