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
from jax.custom_derivatives import SymbolicZero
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


def _exponent_parts(X, m, c0, Pa, Pb):
    """nu = X - m and the row and column parts p, q of log Q_ij = p_i + q_j + (nu C nu^T)_ij."""
    V = X - m[None, :]
    p = c0 + 0.5 * jnp.sum((V @ Pa) * V, axis=1)
    q = 0.5 * jnp.sum((V @ Pb) * V, axis=1)
    return V, p, q


def _log_q(X, m, c0, Pa, Pb, C):
    """The N x N exponent log Q_ij, built as one product [nu C, p, 1] [nu, 1, q]^T.

    Measured with XLA on this CPU (n = 160, 6 output pairs), exp of that product is 1.5x
    faster than exp of the broadcast sum p_i + q_j + (nu C nu^T)_ij when only the sum of
    W o Q is wanted, while the forward pass of the VJP, which also reduces G = W o Q by rows,
    columns and against nu, is ~8 % faster with the broadcast sum (see _qes_fwd)."""
    V, p, q = _exponent_parts(X, m, c0, Pa, Pb)
    one = jnp.ones_like(p)[:, None]
    return jnp.concatenate([V @ C, p[:, None], one], axis=1) @ jnp.concatenate([V, one, q[:, None]], axis=1).T


@jax.custom_vjp
def quadratic_exp_sum(W, X, m, c0, Pa, Pb, C):
    r"""s = sum_ij W_ij Q_ij, log Q_ij = c0 + nu_i^T Pa nu_i / 2 + nu_j^T Pb nu_j / 2 + nu_i^T C nu_j,
    nu_i = x_i - m. W: (N, N), X: (N, D), m: (D,), c0: (), Pa, Pb, C: (D, D), Pa and Pb symmetric.

    The backward pass is hand-written and never stores or recomputes an N x N array
    (unless W or X themselves are differentiated). With G = W o Q, r = G 1, c = G^T 1 and V
    the rows nu_i, every derivative the policy gradient needs is a D x D or D statistic of G,
    taken in the same forward pass as s itself (one N x N x D product, V^T G V):

    ds/dc0 = sum G,  ds/dPa = V^T diag(r) V / 2,  ds/dPb = V^T diag(c) V / 2,  ds/dC = V^T G V,
    ds/dm = -(Pa V^T r + C V^T c + Pb V^T c + C^T V^T r);
    and, only when they are perturbed, ds/dx_i = r_i Pa nu_i + C (G V)_i + c_i Pb nu_i + C^T (G^T V)_i,
    ds/dW = Q (Q recomputed).
    """
    return jnp.sum(W * jnp.exp(_log_q(X, m, c0, Pa, Pb, C)))


def _qes_fwd(W, X, m, c0, Pa, Pb, C):
    w_perturbed, x_perturbed = W.perturbed, X.perturbed
    W, X, m, c0, Pa, Pb, C = (a.value for a in (W, X, m, c0, Pa, Pb, C))
    V, p, q = _exponent_parts(X, m, c0, Pa, Pb)
    G = W * jnp.exp(p[:, None] + q[None, :] + (V @ C) @ V.T)
    r, c = jnp.sum(G, axis=1), jnp.sum(G, axis=0)
    GV = G @ V
    stats = (jnp.sum(r), V.T @ (r[:, None] * V), V.T @ (c[:, None] * V), V.T @ GV, V.T @ r, V.T @ c)
    per_point = (V, r, c, GV, G.T @ V) if x_perturbed else None
    recompute = (X, m, c0) if w_perturbed else None
    return stats[0], (stats, (Pa, Pb, C), per_point, recompute)


def _qes_bwd(res, g):
    (s0, Ma, Mb, Mab, va, vb), (Pa, Pb, C), per_point, recompute = res
    if isinstance(g, SymbolicZero):
        return (None,) * 7
    dm = -g * (Pa @ va + C @ vb + Pb @ vb + C.T @ va)
    dX = None
    if per_point is not None:
        V, r, c, GV, GtV = per_point
        dX = g * (r[:, None] * (V @ Pa) + GV @ C.T + c[:, None] * (V @ Pb) + GtV @ C)
    dW = None
    if recompute is not None:
        X, m, c0 = recompute
        dW = g * jnp.exp(_log_q(X, m, c0, Pa, Pb, C))
    return dW, dX, dm, g * s0, 0.5 * g * Ma, 0.5 * g * Mb, g * Mab


quadratic_exp_sum.defvjp(_qes_fwd, _qes_bwd, symbolic_zeros=True)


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


def _quadratic_coefficients(ls_a, ls_b, sf2_a, sf2_b, S):
    """(c0, Pa, Pb, C) of log Q^{ab}_ij = c0 + nu_i^T Pa nu_i / 2 + nu_j^T Pb nu_j / 2 + nu_i^T C nu_j
    (Q of the module docstring): with Lambda^-1 = diag(1 / ls^2) and T = R^-1 S,
    c0 = log sf2_a + log sf2_b - log|R| / 2, Pa = Lambda_a^-1 T Lambda_a^-1 - Lambda_a^-1,
    Pb likewise, C = Lambda_a^-1 T Lambda_b^-1."""
    D = S.shape[0]
    ia, ib = 1.0 / ls_a**2, 1.0 / ls_b**2
    psi = ia + ib
    p = jnp.sqrt(psi)
    IA = jnp.eye(D) + S * jnp.outer(p, p)                # Psi^1/2 S Psi^1/2 + I
    logdetR = _logdet_spd(IA)                             # |R| = |I + S Psi|
    # T = R^-1 S = Psi^-1 - Psi^-1/2 (I + A)^-1 Psi^-1/2  (symmetric)
    T = jnp.diag(1.0 / psi) - cho_solve(cho_factor(IA, lower=True), jnp.diag(1.0 / p)) / p[:, None]
    T = 0.5 * (T + T.T)
    c0 = jnp.log(sf2_a) + jnp.log(sf2_b) - 0.5 * logdetR
    Pa = ia[:, None] * T * ia[None, :] - jnp.diag(ia)
    Pb = ib[:, None] * T * ib[None, :] - jnp.diag(ib)
    return c0, Pa, Pb, ia[:, None] * T * ib[None, :]


def _second_moment(X, W, ls_a, ls_b, sf2_a, sf2_b, m, S):
    """sum_ij W_ij Q^{ab}_ij under x ~ N(m, S) (Q of the module docstring)."""
    return quadratic_exp_sum(W, X, m, *_quadratic_coefficients(ls_a, ls_b, sf2_a, sf2_b, S))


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
