r"""Moment matching of SE-kernel GPs under a Gaussian input (Deisenroth 2010,
PILCO; used by the paper for eq. 11).

For :math:`x \sim \mathcal N(m, S)` and independent output GPs
:math:`f_a` with posterior weights :math:`\beta_a = (K_a + \sigma_{n,a}^2 I)^{-1} y_a`:

* mean  :math:`\mu_a = \beta_a^\top q_a`,
  :math:`q_{ai} = \sigma_{k,a}^2 |S\Lambda_a^{-1} + I|^{-1/2}
  \exp(-\tfrac12 \nu_i^\top (S + \Lambda_a)^{-1} \nu_i)`, :math:`\nu_i = x_i - m`;
* input-output covariance :math:`\mathrm{cov}(x, f_a) = \sum_i \beta_{ai} q_{ai} S (S+\Lambda_a)^{-1} \nu_i`;
* output covariance :math:`\beta_a^\top Q^{ab} \beta_b - \mu_a\mu_b
  + \delta_{ab}(\sigma_{k,a}^2 - \mathrm{tr}(K_a^{-1} Q^{aa}))`, with
  :math:`Q^{ab}_{ij} = k_a(x_i, m) k_b(x_j, m) |R|^{-1/2} \exp(\tfrac12 z_{ij}^\top R^{-1} S z_{ij})`,
  :math:`R = S(\Lambda_a^{-1} + \Lambda_b^{-1}) + I`, :math:`z_{ij} = \Lambda_a^{-1}\nu_i + \Lambda_b^{-1}\nu_j`.

The mean, covariance and input-output covariance are the exact moments of
the GP prediction under the Gaussian input; only the Gaussian fit to them is
an approximation. Determinants and inverses go through Cholesky factors of
symmetric positive definite matrices, never ``det`` or ``inv``. S may be
singular (deterministic input dimensions).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_factor, cho_solve

from pirem.types import GPPosterior


def _logdet_spd(A):
    L = jnp.linalg.cholesky(A)
    return 2.0 * jnp.sum(jnp.log(jnp.diag(L)))


def _mean_terms(X, beta, ls, sf2, m, S):
    """q (N,), mean (), input-output covariance (D,) of one output GP."""
    D = m.shape[0]
    nu = X - m[None, :]                                   # (N, D)
    Lam = jnp.diag(ls**2)
    cf = cho_factor(S + Lam, lower=True)
    iB_nu = cho_solve(cf, nu.T).T                         # (N, D): (S+Lam)^-1 nu_i
    # |S Lam^-1 + I| = |I + Lam^-1/2 S Lam^-1/2|
    logdet = _logdet_spd(jnp.eye(D) + S / jnp.outer(ls, ls))
    q = sf2 * jnp.exp(-0.5 * jnp.sum(nu * iB_nu, axis=1) - 0.5 * logdet)
    bq = beta * q
    mean = jnp.sum(bq)
    io_cov = S @ (iB_nu.T @ bq)                           # (D,)
    return mean, io_cov


@jax.custom_vjp
def weighted_exp_sum(W, r, c, A, B):
    r"""s = sum_ij W_ij exp(r_i + c_j + (A B^T)_ij). W: (N, N), r, c: (N,), A, B: (N, D).

    The N x N exponent is never stored for the backward pass: the hand-written VJP
    recomputes it, so the gradient of a moment-matched horizon keeps O(N D) per step and
    output pair instead of O(N^2), and each N x N array is a single fused pass:

    ds/dr_i = sum_j G_ij, ds/dc_j = sum_i G_ij, ds/dA = G B, ds/dB = G^T A,
    with G = W o exp(r_i + c_j + A B^T).
    """
    return jnp.sum(W * jnp.exp(r[:, None] + c[None, :] + A @ B.T))


def _wes_fwd(W, r, c, A, B):
    return weighted_exp_sum(W, r, c, A, B), (W, r, c, A, B)


def _wes_bwd(res, g):
    W, r, c, A, B = res
    Q = jnp.exp(r[:, None] + c[None, :] + A @ B.T)
    G = g * W * Q
    # The cotangent of W is only used when W itself is differentiated (then it is
    # needed); under a policy gradient it is dead and XLA drops it.
    return g * Q, jnp.sum(G, axis=1), jnp.sum(G, axis=0), G @ B, G.T @ A


weighted_exp_sum.defvjp(_wes_fwd, _wes_bwd)


def pair_indices(E: int):
    """The E (E + 1) / 2 output pairs a <= b (E[f_a f_b] is symmetric)."""
    return np.triu_indices(E)


def second_moment_weights(post: GPPosterior, latent: bool = True):
    r"""W^{ab} = \beta_a \beta_b^\top - \delta_{ab} K_a^{-1} for every pair a <= b, (P, N, N),
    so that :math:`E[f_a f_b] = \sum_{ij} W^{ab}_{ij} Q^{ab}_{ij} + \delta_{ab}\sigma_{k,a}^2`.
    It depends on the GP only, not on the input distribution: compute it once per
    posterior and pass it to :func:`gp_moments` for every step of a horizon."""
    ia, ib = pair_indices(post.beta.shape[0])
    W = post.beta[ia][:, :, None] * post.beta[ib][:, None, :]
    if latent:
        W = W - jnp.where(jnp.asarray(ia == ib)[:, None, None], post.iK[ia], 0.0)
    return W


def _second_moment(X, W, ls_a, ls_b, sf2_a, sf2_b, m, S):
    """sum_ij W_ij Q^{ab}_ij under x ~ N(m, S) (Q of the module docstring)."""
    D = m.shape[0]
    nu = X - m[None, :]
    ia, ib = 1.0 / ls_a**2, 1.0 / ls_b**2
    za, zb = nu * ia[None, :], nu * ib[None, :]           # (N, D)
    log_ka = jnp.log(sf2_a) - 0.5 * jnp.sum(nu * za, axis=1)
    log_kb = jnp.log(sf2_b) - 0.5 * jnp.sum(nu * zb, axis=1)
    psi = ia + ib
    p = jnp.sqrt(psi)
    A = S * jnp.outer(p, p)                               # Psi^1/2 S Psi^1/2
    IA = jnp.eye(D) + A
    logdetR = _logdet_spd(IA)                             # |R| = |I + S Psi|
    # T = R^-1 S = Psi^-1 - Psi^-1/2 (I + A)^-1 Psi^-1/2  (symmetric)
    T = jnp.diag(1.0 / psi) - cho_solve(cho_factor(IA, lower=True), jnp.diag(1.0 / p)) / p[:, None]
    T = 0.5 * (T + T.T)
    zaT = za @ T
    aa = 0.5 * jnp.sum(zaT * za, axis=1)
    bb = 0.5 * jnp.sum((zb @ T) * zb, axis=1)
    # log Q_ij = (log k_a,i + aa_i - logdetR / 2) + (log k_b,j + bb_j) + za_i^T T zb_j
    return weighted_exp_sum(W, log_ka + aa - 0.5 * logdetR, log_kb + bb, zaT, zb)


def gp_moments(post: GPPosterior, m, S, latent: bool = True, weights=None):
    """Moments of f(x), x ~ N(m, S), for the E output GPs of ``post``.

    m: (D,), S: (D, D). Returns mean (E,), cov (E, E), io_cov (D, E) = cov(x, f).
    ``latent=False`` treats f as the deterministic posterior mean (the RBF
    policy of eq. 9), dropping the GP's own predictive variance. ``weights``:
    :func:`second_moment_weights` of ``post`` with the same ``latent``, when the
    caller has it (computed here otherwise).
    """
    if m.ndim != 1 or S.shape != (m.shape[0], m.shape[0]):
        raise ValueError(f"gp_moments wants m: (D,), S: (D, D); got {m.shape}, {S.shape}")
    mean, io_cov = jax.vmap(_mean_terms, in_axes=(None, 0, 0, 0, None, None))(
        post.X, post.beta, post.lengthscale, post.signal_var, m, S)
    E = mean.shape[0]
    ia, ib = pair_indices(E)
    W = second_moment_weights(post, latent) if weights is None else weights
    upper = jax.vmap(_second_moment, in_axes=(None, 0, 0, 0, 0, 0, None, None))(
        post.X, W, post.lengthscale[ia], post.lengthscale[ib],
        post.signal_var[ia], post.signal_var[ib], m, S)
    if latent:
        upper = upper + jnp.where(jnp.asarray(ia == ib), post.signal_var[ia], 0.0)
    second = jnp.zeros((E, E), dtype=upper.dtype).at[ia, ib].set(upper).at[ib, ia].set(upper)
    cov = second - jnp.outer(mean, mean)
    cov = 0.5 * (cov + cov.T)
    return mean, cov, io_cov.T
