r"""Squared-exponential ARD Gaussian processes on fixed-capacity masked data.

One independent GP per output dimension (the paper's eq. 8), with kernel

.. math:: k(x_i, x_j) = \sigma_k^2 \exp(-\tfrac12 (x_i-x_j)^\top \Lambda^{-1} (x_i-x_j)),
          \quad \Lambda = \mathrm{diag}(l_1^2, \dots, l_D^2),

and hyperparameters :math:`\Lambda, \sigma_k^2, \sigma_n^2` found by evidence
maximisation (Rasmussen & Williams, ch. 5) with L-BFGS from optax.

Padding points (mask 0) are given a unit diagonal and zero targets, so they add
nothing to the evidence and nothing to predictions; every array keeps its shape.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pirem import threads
from pirem.arrays import device
from pirem.types import GPData, GPParams, GPPosterior

# Jitter ladder for Cholesky: sqrt(float64 eps) ~ 1.5e-8 first, then larger,
# so a near-singular Gram matrix is retried rather than producing NaNs.
JITTERS = (1.5e-8, 1e-6, 1e-4, 1e-2)


def se_kernel(x1, x2, lengthscale, signal_var):
    """k(x1, x2) for one pair of points. x1, x2: (D,), lengthscale: (D,)."""
    r = (x1 - x2) / lengthscale
    return signal_var * jnp.exp(-0.5 * jnp.dot(r, r))


def gram(XA, XB, lengthscale, signal_var):
    """K[i, j] = k(XA[i], XB[j]). XA: (N, D), XB: (M, D) -> (N, M)."""
    row = jax.vmap(se_kernel, in_axes=(None, 0, None, None))
    return jax.vmap(row, in_axes=(0, None, None, None))(XA, XB, lengthscale, signal_var)


def safe_cholesky(A):
    """Cholesky of a symmetric positive (semi)definite matrix, retried with
    growing jitter (relative to the mean diagonal) until it is finite."""
    scale = jnp.mean(jnp.diag(A))
    eye = jnp.eye(A.shape[0], dtype=A.dtype)

    def attempt(i, L):
        ok = jnp.all(jnp.isfinite(L))
        L_new = jnp.linalg.cholesky(A + JITTERS[min(i, len(JITTERS) - 1)] * scale * eye)
        return jnp.where(ok, L, L_new)

    L = jnp.linalg.cholesky(A + JITTERS[0] * scale * eye)
    for i in range(1, len(JITTERS)):
        L = attempt(i, L)
    return L


def masked_gram(X, mask, lengthscale, signal_var, noise_var):
    """K + s_n^2 I on the real points, identity on the padding. -> (N, N)."""
    K = gram(X, X, lengthscale, signal_var) + noise_var * jnp.eye(X.shape[0])
    outer = mask[:, None] * mask[None, :]
    return K * outer + jnp.diag(1.0 - mask)


def neg_log_evidence_1d(X, y, mask, log_ls, log_sf, log_sn):
    """-log p(y | X, theta) for one output GP, padding excluded. y: (N,)."""
    A = masked_gram(X, mask, jnp.exp(log_ls), jnp.exp(2 * log_sf), jnp.exp(2 * log_sn))
    L = safe_cholesky(A)
    y = y * mask
    alpha = jax.scipy.linalg.cho_solve((L, True), y)
    n = jnp.sum(mask)
    return 0.5 * y @ alpha + jnp.sum(jnp.log(jnp.diag(L))) + 0.5 * n * jnp.log(2 * jnp.pi)


def hyper_penalty(log_ls, log_sf, log_sn, log_ls_ref, snr_max=1000.0, ls_max_ratio=100.0):
    """Soft bounds in the spirit of PILCO's hyperparameter penalty: lengthscales
    within a factor ``ls_max_ratio`` of the data spread, signal-to-noise below
    ``snr_max``. Steep (power 30) so it is ~0 inside the bounds."""
    p = 30
    ls = jnp.sum(((log_ls - log_ls_ref) / jnp.log(ls_max_ratio)) ** p)
    snr = ((log_sf - log_sn) / jnp.log(snr_max)) ** p
    return ls + snr


def init_params(data: GPData, noise_floor: float = 1e-3) -> GPParams:
    """Data-driven starting point: lengthscale = input std, signal std = target
    std, noise std = signal std / 10 (E outputs share the input statistics)."""
    w = data.mask / jnp.maximum(jnp.sum(data.mask), 1.0)
    mx = w @ data.X
    sx = jnp.sqrt(w @ (data.X - mx[None, :]) ** 2) + 1e-3
    my = w @ data.Y
    sy = jnp.sqrt(w @ (data.Y - my[None, :]) ** 2) + noise_floor
    E = data.Y.shape[1]
    return GPParams(
        log_lengthscale=jnp.tile(jnp.log(sx), (E, 1)),
        log_signal_std=jnp.log(sy),
        log_noise_std=jnp.log(sy / 10.0),
    )


@partial(jax.jit, static_argnames=("steps",))
def fit(data: GPData, steps: int = 100) -> tuple[GPParams, jnp.ndarray]:
    """Evidence maximisation for every output GP (vmapped), L-BFGS, fixed number
    of steps so the compiled code is independent of the data. Returns the
    hyperparameters and the final negative log evidence per output, (E,)."""
    p0 = init_params(data)
    ls_ref = p0.log_lengthscale

    def fit_one(y, log_ls0, log_sf0, log_sn0, ls_ref_e):
        def loss(theta):
            log_ls, log_sf, log_sn = theta
            return neg_log_evidence_1d(data.X, y, data.mask, log_ls, log_sf, log_sn) + \
                hyper_penalty(log_ls, log_sf, log_sn, ls_ref_e)

        opt = optax.lbfgs()
        value_and_grad = optax.value_and_grad_from_state(loss)
        theta0 = (log_ls0, log_sf0, log_sn0)

        def step(carry, _):
            theta, state = carry
            value, grad = value_and_grad(theta, state=state)
            updates, state = opt.update(grad, state, theta, value=value, grad=grad, value_fn=loss)
            new = optax.apply_updates(theta, updates)
            finite = jnp.all(jnp.array([jnp.all(jnp.isfinite(t)) for t in jax.tree.leaves(new)]))
            new = jax.tree.map(lambda a, b: jnp.where(finite, a, b), new, theta)
            return (new, state), None

        (theta, _), _ = jax.lax.scan(step, (theta0, opt.init(theta0)), None, length=steps)
        return theta, loss(theta)

    # lax.map, not vmap: a batched Cholesky of >= ~96 points is split over the
    # CPU thread pool by jaxlib, and inside a compiled loop on a 2-core machine
    # that deadlocks (every pool thread waits on the batch). One output at a time.
    (log_ls, log_sf, log_sn), nle = jax.lax.map(
        lambda a: fit_one(*a),
        (data.Y.T, p0.log_lengthscale, p0.log_signal_std, p0.log_noise_std, ls_ref))
    return GPParams(log_ls, log_sf, log_sn), nle


def fit_parallel(data: GPData, steps: int = 100, workers: int | None = None) -> tuple[GPParams, jnp.ndarray]:
    """:func:`fit`, one output GP per call, the calls spread over ``workers`` threads (default:
    the cores this process may use). The outputs' evidence maximisations are independent, so this returns
    :func:`fit`'s result (same code per output; equal to 1e-10 in ``tests/test_gp.py``) in
    less time: XLA runs calls from two threads on two cores (the GIL is released while a
    compiled program runs). Measured at the cart-pole's size (n = 128, D = 10, E = 4):
    3.9 s one output after another, 2.6 s on 2 threads. Every call has the shape of one
    output, so it compiles once whatever E is."""
    E = data.Y.shape[1]
    if min(E, workers or threads.cores()) <= 1:
        return fit(data, steps=steps)
    parts = threads.map_on_cores(lambda e: fit(data._replace(Y=data.Y[:, e:e + 1]), steps=steps), range(E), workers)
    params = GPParams(*(jnp.concatenate([p[0][k] for p in parts]) for k in range(3)))
    return params, jnp.concatenate([p[1] for p in parts])


@jax.jit
def posterior(data: GPData, params: GPParams) -> GPPosterior:
    """Precompute beta = (K + s_n^2 I)^-1 y and the inverse Gram per output."""

    def one(y, log_ls, log_sf, log_sn):
        A = masked_gram(data.X, data.mask, jnp.exp(log_ls), jnp.exp(2 * log_sf), jnp.exp(2 * log_sn))
        L = safe_cholesky(A)
        beta = jax.scipy.linalg.cho_solve((L, True), y * data.mask)
        iK = jax.scipy.linalg.cho_solve((L, True), jnp.eye(A.shape[0]))
        iK = iK * (data.mask[:, None] * data.mask[None, :])
        return beta, iK

    beta, iK = jax.lax.map(lambda a: one(*a), (  # lax.map: see fit()
        data.Y.T, params.log_lengthscale, params.log_signal_std, params.log_noise_std))
    return GPPosterior(data.X, beta, iK, jnp.exp(params.log_lengthscale), jnp.exp(2 * params.log_signal_std))


@jax.jit
def sparse_posterior(data: GPData, Z: GPData, params: GPParams) -> GPPosterior:
    r"""FITC (Snelson & Ghahramani 2006; Quinonero-Candela & Rasmussen 2005): every point of
    ``data`` seen through the inducing inputs ``Z.X`` (mask ``Z.mask``), as a posterior that
    the moment matching uses unchanged, as PILCO's sparse GP does:

    .. math:: \Lambda = \mathrm{diag}(K_{nn} - Q_{nn}) + \sigma_n^2 I,\quad
              Q_{nn} = K_{nm} K_{mm}^{-1} K_{mn},\quad
              A = K_{mm} + K_{mn} \Lambda^{-1} K_{nm},

    mean :math:`k_{*m}\beta` with :math:`\beta = A^{-1} K_{mn} \Lambda^{-1} y`, latent variance
    :math:`k_{**} - k_{*m}(K_{mm}^{-1} - A^{-1}) k_{m*}`. So X := Z, beta := beta and
    iK := K_mm^-1 - A^-1 in :class:`GPPosterior`: eqs. (11)-(12) cost O(m^2) per step whatever
    the number n of data points, and building the posterior O(n m^2). With Z = X it is the
    full GP (up to jitter)."""
    zm = Z.mask

    def one(y, log_ls, log_sf, log_sn):
        ls, sf2, sn2 = jnp.exp(log_ls), jnp.exp(2 * log_sf), jnp.exp(2 * log_sn)
        Kmm = gram(Z.X, Z.X, ls, sf2) * (zm[:, None] * zm[None, :]) + jnp.diag(1.0 - zm)
        Lm = safe_cholesky(Kmm)
        Kmn = gram(Z.X, data.X, ls, sf2) * zm[:, None]                      # (m, n)
        V = jax.scipy.linalg.solve_triangular(Lm, Kmn, lower=True)          # Lm^-1 K_mn
        lam = jnp.maximum(sf2 - jnp.sum(V**2, axis=0), 0.0) + sn2           # FITC diagonal
        w = data.mask / lam                                                  # padding: weight 0
        # A = Lm B Lm^T with B = I + V Lambda^-1 V^T >= I (well conditioned), so that
        # A^-1 = Lm^-T B^-1 Lm^-1 and K_mm^-1 - A^-1 = Lm^-T (I - B^-1) Lm^-1.
        eye = jnp.eye(Kmm.shape[0])
        B = eye + (V * w[None, :]) @ V.T
        Lb = jnp.linalg.cholesky(0.5 * (B + B.T))
        solve_m = lambda M: jax.scipy.linalg.solve_triangular(Lm, M, lower=True, trans="T")  # noqa: E731
        beta = solve_m(jax.scipy.linalg.cho_solve((Lb, True), V @ (w * y)))
        Linv = jax.scipy.linalg.solve_triangular(Lm, eye, lower=True)       # Lm^-1
        C = eye - jax.scipy.linalg.cho_solve((Lb, True), eye)               # I - B^-1
        iK = Linv.T @ C @ Linv
        iK = 0.5 * (iK + iK.T) * (zm[:, None] * zm[None, :])
        return beta * zm, iK

    beta, iK = jax.lax.map(lambda a: one(*a), (  # lax.map: see fit()
        data.Y.T, params.log_lengthscale, params.log_signal_std, params.log_noise_std))
    return GPPosterior(Z.X, beta, iK, jnp.exp(params.log_lengthscale), jnp.exp(2 * params.log_signal_std))


def predict(post: GPPosterior, x):
    """Predictive mean and latent variance at a deterministic input. x: (D,) -> (E,), (E,)."""

    def one(beta, iK, ls, sf2):
        k = jax.vmap(se_kernel, in_axes=(None, 0, None, None))(x, post.X, ls, sf2)
        return k @ beta, sf2 - k @ iK @ k

    return jax.vmap(one)(post.beta, post.iK, post.lengthscale, post.signal_var)


def make_data(X, Y, capacity: int) -> GPData:
    """Pad (N, D) inputs and (N, E) targets to ``capacity`` rows with a mask."""
    X = np.asarray(X, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    n = X.shape[0]
    if n > capacity:
        raise ValueError(f"{n} points exceed GP capacity {capacity}")
    pad = capacity - n
    return GPData(                                   # padded on the host: no program per n
        X=device(np.concatenate([X, np.zeros((pad, X.shape[1]))])),
        Y=device(np.concatenate([Y, np.zeros((pad, Y.shape[1]))])),
        mask=device(np.concatenate([np.ones(n), np.zeros(pad)])),
    )


def capacity_for(n: int, minimum: int = 64) -> int:
    """Smallest power-of-two multiple of ``minimum`` holding n points: the
    capacity grows by doubling, so it recompiles O(log n) times at most."""
    cap = minimum
    while cap < n:
        cap *= 2
    return cap
