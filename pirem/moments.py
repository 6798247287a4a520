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


def _exponent_parts(X, m, c0, Pa, Pb, C):
    """nu = X - m (N, D), and per pair p the row and column parts p_i, q_j (P, N) and
    U = nu C_p (P, N, D) of log Q^p_ij = p_i + q_j + (U nu^T)_ij."""
    V = X - m[None, :]
    p = c0[:, None] + 0.5 * jnp.einsum("nd,pde,ne->pn", V, Pa, V)
    q = 0.5 * jnp.einsum("nd,pde,ne->pn", V, Pb, V)
    return V, p, q, jnp.einsum("nd,pde->pne", V, C)


def _log_q(X, m, c0, Pa, Pb, C):
    """nu = X - m (N, D) and the exponents log Q^p_ij (P, N, N) of every pair p.

    The bilinear part nu_i^T C^p nu_j of all P pairs is one plain (P N, D) x (D, N) product, not
    P small batched ones: measured with XLA on this CPU (n = 160, D = 4, 6 pairs), the stacked
    product, exp and the VJP's statistics take 0.89 ms against 1.16 ms for the same work vmapped
    pair by pair (the batched dot with an inner dimension of 4 was as slow as the exp itself)."""
    V, p, q, U = _exponent_parts(X, m, c0, Pa, Pb, C)
    P, N, D = U.shape
    return V, p[:, :, None] + q[:, None, :] + (U.reshape(P * N, D) @ V.T).reshape(P, N, N)


def _log_q_augmented(X, m, c0, Pa, Pb, C):
    """log Q^p (P, N, N) as P products [nu C_p, p_p, 1] [nu, 1, q_p]^T, for the primal alone
    (no gradient): measured on this CPU (J without its gradient, n = 160), this is 30.8 ms
    against 36.4 ms with :func:`_log_q`'s broadcast sum, which the VJP needs anyway."""
    V, p, q, U = _exponent_parts(X, m, c0, Pa, Pb, C)
    one = jnp.ones(p.shape + (1,))
    left = jnp.concatenate([U, p[:, :, None], one], axis=2)
    right = jnp.concatenate([jnp.broadcast_to(V, U.shape), one, q[:, :, None]], axis=2)
    return jnp.einsum("pnk,pmk->pnm", left, right)


@jax.custom_vjp
def quadratic_exp_sum(W, X, m, c0, Pa, Pb, C):
    r"""s_p = sum_ij W^p_ij Q^p_ij for P pairs at once, log Q^p_ij = c0_p + nu_i^T Pa_p nu_i / 2
    + nu_j^T Pb_p nu_j / 2 + nu_i^T C_p nu_j, nu_i = x_i - m. W: (P, N, N), X: (N, D), m: (D,),
    c0: (P,), Pa, Pb, C: (P, D, D), Pa and Pb symmetric. Returns s: (P,).

    The backward pass is hand-written and never stores or recomputes an N x N array
    (unless W or X themselves are differentiated). With G = W o Q (per pair), r = G 1,
    c = G^T 1 and V the rows nu_i, every derivative the policy gradient needs is a D x D or D
    statistic of G, taken in the same forward pass as s itself (one (P N, N) x (N, D) product,
    G V):

    ds/dc0 = sum G,  ds/dPa = V^T diag(r) V / 2,  ds/dPb = V^T diag(c) V / 2,  ds/dC = V^T G V,
    ds/dm = -(Pa V^T r + C V^T c + Pb V^T c + C^T V^T r);
    and, only when they are perturbed, ds/dx_i = r_i Pa nu_i + C (G V)_i + c_i Pb nu_i + C^T (G^T V)_i,
    ds/dW = Q (Q recomputed).
    """
    return jnp.sum(W * jnp.exp(_log_q_augmented(X, m, c0, Pa, Pb, C)), axis=(1, 2))


def _qes_fwd(W, X, m, c0, Pa, Pb, C):
    w_perturbed, x_perturbed = W.perturbed, X.perturbed
    W, X, m, c0, Pa, Pb, C = (a.value for a in (W, X, m, c0, Pa, Pb, C))
    V, log_q = _log_q(X, m, c0, Pa, Pb, C)
    G = W * jnp.exp(log_q)
    P, N, D = G.shape[0], G.shape[1], V.shape[1]
    r, c = jnp.sum(G, axis=2), jnp.sum(G, axis=1)                      # (P, N)
    GV = (G.reshape(P * N, N) @ V).reshape(P, N, D)
    stats = (jnp.sum(r, axis=1), jnp.einsum("pn,nd,ne->pde", r, V, V), jnp.einsum("pn,nd,ne->pde", c, V, V),
             jnp.einsum("nd,pne->pde", V, GV), r @ V, c @ V)
    per_point = (V, r, c, GV, jnp.einsum("pij,id->pjd", G, V)) if x_perturbed else None
    recompute = (X, m, c0) if w_perturbed else None
    return stats[0], (stats, (Pa, Pb, C), per_point, recompute)


def _qes_bwd(res, g):
    (s0, Ma, Mb, Mab, va, vb), (Pa, Pb, C), per_point, recompute = res
    if isinstance(g, SymbolicZero):
        return (None,) * 7
    Ct = jnp.swapaxes(C, 1, 2)
    dm = -(jnp.einsum("p,pde,pe->d", g, Pa + Ct, va) + jnp.einsum("p,pde,pe->d", g, Pb + C, vb))
    dX = None
    if per_point is not None:
        V, r, c, GV, GtV = per_point
        dX = (jnp.einsum("p,pn,nd,pde->ne", g, r, V, Pa) + jnp.einsum("p,pnd,ped->ne", g, GV, C)
              + jnp.einsum("p,pn,nd,pde->ne", g, c, V, Pb) + jnp.einsum("p,pnd,pde->ne", g, GtV, C))
    dW = None
    if recompute is not None:
        X, m, c0 = recompute
        dW = g[:, None, None] * jnp.exp(_log_q(X, m, c0, Pa, Pb, C)[1])
    gg = g[:, None, None]
    return dW, dX, dm, g * s0, 0.5 * gg * Ma, 0.5 * gg * Mb, gg * Mab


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


def _second_moments(X, W, ls_a, ls_b, sf2_a, sf2_b, m, S):
    """sum_ij W^p_ij Q^{a_p b_p}_ij under x ~ N(m, S) for P pairs (Q of the module docstring).
    W: (P, N, N), ls_a, ls_b: (P, D), sf2_a, sf2_b: (P,)."""
    coeffs = jax.vmap(_quadratic_coefficients, in_axes=(0, 0, 0, 0, None))(ls_a, ls_b, sf2_a, sf2_b, S)
    return quadratic_exp_sum(W, X, m, *coeffs)


def _second_moment(X, W, ls_a, ls_b, sf2_a, sf2_b, m, S):
    """One pair of :func:`_second_moments`: W (N, N), ls (D,), sf2 ()."""
    return _second_moments(X, W[None], ls_a[None], ls_b[None], sf2_a[None], sf2_b[None], m, S)[0]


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
    upper = _second_moments(
        post.X, W, post.lengthscale[ia], post.lengthscale[ib],
        post.signal_var[ia], post.signal_var[ib], m, S)
    if latent:
        upper = upper + jnp.where(jnp.asarray(ia == ib), post.signal_var[ia], 0.0)
    second = jnp.zeros((E, E), dtype=upper.dtype).at[ia, ib].set(upper).at[ib, ia].set(upper)
    cov = second - jnp.outer(mean, mean)
    cov = 0.5 * (cov + cov.T)
    return mean, cov, io_cov.T
