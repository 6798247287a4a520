"""Moment matching against Monte Carlo (>= 1e5 samples) and finite differences.

Tolerances: the Monte Carlo standard error of each estimate is computed from
the samples, and every analytic moment must lie within 4 standard errors (plus
a 1e-9 floor): a false failure is a 6e-5 event per quantity.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pirem import gp, policy
from pirem.cost import expected_saturating_cost, saturating_cost
from pirem.moments import gp_moments

N_MC = 200_000


def random_gp(key, n=25, D=3, E=2):
    kx, ky, kl = jax.random.split(key, 3)
    X = jax.random.normal(kx, (n, D))
    Y = jnp.stack([jnp.sin(X @ jnp.arange(1.0, D + 1)), jnp.cos(X[:, 0]) * X[:, -1]], axis=1)[:, :E]
    Y = Y + 0.05 * jax.random.normal(ky, Y.shape)
    params = gp.GPParams(
        log_lengthscale=jnp.log(0.6 + jax.random.uniform(kl, (E, D))),
        log_signal_std=jnp.log(jnp.array([1.0, 0.7])[:E]),
        log_noise_std=jnp.log(jnp.array([0.05, 0.1])[:E]),
    )
    data = gp.make_data(X, Y, capacity=32)  # 7 padding points exercise the mask
    return data, gp.posterior(data, params)


def random_gaussian(key, D, scale=0.3):
    k1, k2 = jax.random.split(key)
    A = scale * jax.random.normal(k2, (D, D))
    return 0.3 * jax.random.normal(k1, (D,)), A @ A.T + 0.02 * jnp.eye(D)



def within(analytic, samples_stat, stderr, k=4.0):
    analytic, samples_stat, stderr = map(np.asarray, (analytic, samples_stat, stderr))
    assert np.all(np.abs(analytic - samples_stat) <= k * stderr + 1e-9), (
        f"analytic {analytic} vs MC {samples_stat} (stderr {stderr})")


def mc_moments(f_samples, x_samples):
    """Mean, covariance, cov(x, f) and their standard errors from samples."""
    n = f_samples.shape[0]
    fm, xm = f_samples.mean(0), x_samples.mean(0)
    fc, xc = f_samples - fm, x_samples - xm
    cov = fc.T @ fc / n
    io = xc.T @ fc / n
    se_mean = f_samples.std(0) / np.sqrt(n)
    se_cov = np.std(fc[:, :, None] * fc[:, None, :], axis=0) / np.sqrt(n)
    se_io = np.std(xc[:, :, None] * fc[:, None, :], axis=0) / np.sqrt(n)
    return fm, cov, io, se_mean, se_cov, se_io


def check_against_monte_carlo(post, m, S, mean, cov, io):
    """The analytic moments (mean, cov, io) of f(x), x ~ N(m, S), against N_MC samples of the
    posterior's own predictive distribution (gp.predict's mean and latent variance). Returns the
    smallest sampled latent variance."""
    xs = jax.random.multivariate_normal(jax.random.PRNGKey(7), m, S, (N_MC,))
    mu, var = jax.vmap(lambda x: gp.predict(post, x))(xs)      # (N, E) each
    # Sample f ~ GP posterior at each x (independent outputs): f = mu + sqrt(var) eps.
    eps = jax.random.normal(jax.random.PRNGKey(8), mu.shape)
    fs = np.asarray(mu + jnp.sqrt(jnp.maximum(var, 0.0)) * eps)
    fm, fcov, fio, se_m, se_c, se_io = mc_moments(fs, np.asarray(xs))
    within(mean, fm, se_m)
    within(cov, fcov, se_c)
    within(io, fio, se_io)
    return float(jnp.min(var))


@pytest.mark.parametrize("seed", [0, 1])
def test_gp_moments_match_monte_carlo(seed):
    key = jax.random.PRNGKey(seed)
    data, post = random_gp(key)
    m, S = random_gaussian(jax.random.PRNGKey(100 + seed), 3)
    mean, cov, io = gp_moments(post, m, S)

    check_against_monte_carlo(post, m, S, mean, cov, io)


def test_gp_moments_deterministic_dims_and_limit():
    """With S -> 0 the moments reduce to the GP prediction at m (singular S allowed)."""
    _, post = random_gp(jax.random.PRNGKey(3))
    m = jnp.array([0.1, -0.2, 0.3])
    mean, cov, io = gp_moments(post, m, 1e-12 * jnp.eye(3))
    mu, var = gp.predict(post, m)
    np.testing.assert_allclose(mean, mu, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(np.diag(cov), var, rtol=1e-5, atol=1e-7)
    # One deterministic dimension: no input-output covariance along it.
    S = jnp.diag(jnp.array([0.0, 0.1, 0.2]))
    _, _, io = gp_moments(post, m, S)
    np.testing.assert_allclose(io[0], 0.0, atol=1e-12)


def test_policy_rbf_and_squash_moments_match_monte_carlo():
    key = jax.random.PRNGKey(4)
    params = policy.init_params(key, jnp.zeros(2), jnp.array([1.0, 2.0]), 15)
    params = params._replace(targets=2.0 * params.targets / 0.1 * 0.3)
    pi = policy.as_posterior(params)
    m, S = jnp.array([0.2, -0.4]), jnp.array([[0.3, 0.05], [0.05, 0.6]])
    xs = jax.random.multivariate_normal(jax.random.PRNGKey(9), m, S, (N_MC,))
    # 1) The RBF output a(x): exact moments (deterministic GP mean).
    a_mean, a_var, a_io = gp_moments(pi, m, S, latent=False)
    a = np.asarray(jax.vmap(lambda x: gp.predict(pi, x)[0])(xs))
    fm, fc, fio, se_m, se_c, se_io = mc_moments(a, np.asarray(xs))
    within(a_mean, fm, se_m)
    within(a_var, fc, se_c)
    within(a_io, fio, se_io)
    # 2) The squashing of a Gaussian a ~ N(mu, s): exact.
    mu, s, u_max = 0.7, 0.9, 5.0
    aa = mu + np.sqrt(s) * np.asarray(jax.random.normal(jax.random.PRNGKey(10), (N_MC,)))
    u = np.asarray(policy.squash(jnp.asarray(aa), u_max))
    mean_u, var_u, gain = policy.squash_moments(jnp.array([mu]), jnp.array([[s]]), jnp.array([u_max]))
    fm, fc, fio, se_m, se_c, se_io = mc_moments(u[:, None], aa[:, None])
    within(mean_u[0], fm[0], se_m[0])
    within(var_u[0, 0], fc[0, 0], se_c[0, 0])
    within(s * gain[0, 0], fio[0, 0], se_io[0, 0])       # cov(a, u) = s E[du/da]
    assert np.all(np.abs(u) <= u_max + 1e-12)


def test_two_actuator_policy_moments_match_monte_carlo():
    """Two outputs: the squashing's joint moments of correlated pre-squash outputs (exact), and
    the whole policy's mean, covariance and cov(x, u) against sampled states (the squashing of
    a Gaussian fit of the RBF outputs, as in PILCO: within 10 % of the largest entry plus Monte
    Carlo error; each
    output's marginals equal a one-output policy's to 1e-12)."""
    mu, S, u_max = jnp.array([0.7, -0.3]), jnp.array([[0.9, -0.5], [-0.5, 0.6]]), jnp.array([5.0, 2.0])
    aa = np.asarray(jax.random.multivariate_normal(jax.random.PRNGKey(20), mu, S, (N_MC,)))
    u = np.asarray(jax.vmap(lambda a: policy.squash(a, u_max))(jnp.asarray(aa)))
    mean_u, cov_u, gain = policy.squash_moments(mu, S, u_max)
    fm, fc, fio, se_m, se_c, se_io = mc_moments(u, aa)
    within(mean_u, fm, se_m)
    within(cov_u, fc, se_c)
    within(S @ gain.T, fio, se_io)
    params = policy.init_params(jax.random.PRNGKey(21), jnp.zeros(2), jnp.array([1.0, 2.0]), 15, n_u=2)
    params = params._replace(targets=params.targets * 3.0)
    pi = policy.as_posterior(params)
    m, Sx = jnp.array([0.2, -0.4]), jnp.array([[0.02, 0.005], [0.005, 0.03]])
    for e in range(2):   # each output's marginal moments are those of a one-output policy
        one = policy.as_posterior(params._replace(targets=params.targets[:, e:e + 1]))
        mean1, cov1, c1 = policy.action_moments(one, m, Sx, u_max[e:e + 1])
        mean2, cov2, c2 = policy.action_moments(pi, m, Sx, u_max)
        np.testing.assert_allclose(mean1, mean2[e:e + 1], atol=1e-12)
        np.testing.assert_allclose(cov1, cov2[e:e + 1, e:e + 1], atol=1e-12)
        np.testing.assert_allclose(c1, c2[:, e:e + 1], atol=1e-12)
    xs = jax.random.multivariate_normal(jax.random.PRNGKey(22), m, Sx, (N_MC,))
    us = np.asarray(jax.vmap(lambda x: policy.action(pi, x, u_max))(xs))
    assert us.shape == (N_MC, 2) and np.all(np.abs(us) <= np.asarray(u_max) + 1e-12)
    mean_u, cov_u, c_xu = policy.action_moments(pi, m, Sx, u_max)
    fm, fc, fio, se_m, se_c, se_io = mc_moments(us, np.asarray(xs))
    for got, mc, se in ((mean_u, fm, se_m), (cov_u, fc, se_c), (c_xu, fio, se_io)):
        np.testing.assert_allclose(got, mc, atol=0.1 * np.max(np.abs(mc)) + 4 * np.max(se))


def test_expected_cost_matches_monte_carlo():
    m, S = jnp.array([2.8, 0.5]), jnp.array([[0.2, 0.05], [0.05, 0.5]])
    goal, width = jnp.array([np.pi, 0.0]), jnp.array([0.5, 1.5])
    xs = jax.random.multivariate_normal(jax.random.PRNGKey(11), m, S, (N_MC,))
    c = np.asarray(jax.vmap(saturating_cost, in_axes=(0, None, None))(xs, goal, width))
    within(expected_saturating_cost(m, S, goal, width), c.mean(), c.std() / np.sqrt(N_MC))
    # Scalar width and the deterministic limit.
    np.testing.assert_allclose(expected_saturating_cost(m, 0.0 * S, goal, 1.0),
                               saturating_cost(m, goal, 1.0), atol=1e-12)


def _fd_check(f, x, eps=1e-6, rtol=1e-4, atol=1e-7):
    g = jax.jit(jax.grad(f))(x)
    f = jax.jit(f)            # one compilation for the 2 x x.size evaluations, not op-by-op dispatch
    flat = np.asarray(x).ravel()
    fd = np.zeros_like(flat)
    for i in range(flat.size):
        e = np.zeros_like(flat)
        e[i] = eps
        fd[i] = (f(jnp.asarray((flat + e).reshape(np.shape(x)))) -
                 f(jnp.asarray((flat - e).reshape(np.shape(x))))) / (2 * eps)
    np.testing.assert_allclose(np.asarray(g).ravel(), fd, rtol=rtol, atol=atol)


def test_gradients_match_finite_differences():
    _, post = random_gp(jax.random.PRNGKey(5))
    m0, S = random_gaussian(jax.random.PRNGKey(6), 3)

    def f_gp(m):
        mean, cov, io = gp_moments(post, m, S)
        return jnp.sum(mean) + jnp.sum(cov) + jnp.sum(io)

    _fd_check(f_gp, m0)
    params = policy.init_params(jax.random.PRNGKey(12), jnp.zeros(2), jnp.array([1.0, 2.0]), 10)
    m, S2 = jnp.array([0.1, 0.3]), jnp.array([[0.2, 0.0], [0.0, 0.3]])

    def f_pol(targets):
        mu, var, c = policy.action_moments(policy.as_posterior(params._replace(targets=targets)), m, S2, 5.0)
        return jnp.sum(mu) + jnp.sum(var) + jnp.sum(c)

    _fd_check(f_pol, params.targets)
    _fd_check(lambda mm: expected_saturating_cost(mm, S2, jnp.array([np.pi, 0.0]), 1.0), m)


def _naive_second_moment(X, W, ls_a, ls_b, sf2_a, sf2_b, m, S):
    """sum_ij W_ij Q_ij with Q_ij written out entry by entry as in Deisenroth (2010), eq. 2.53:
    k_a(x_i, m) k_b(x_j, m) |R|^-1/2 exp(z_ij^T R^-1 S z_ij / 2), with a plain inverse and det."""
    D = m.shape[0]
    La, Lb = jnp.diag(1.0 / ls_a**2), jnp.diag(1.0 / ls_b**2)
    R = S @ (La + Lb) + jnp.eye(D)
    RiS = jnp.linalg.inv(R) @ S

    def q(xi, xj):
        ni, nj = xi - m, xj - m
        z = La @ ni + Lb @ nj
        ka = sf2_a * jnp.exp(-0.5 * ni @ La @ ni)
        kb = sf2_b * jnp.exp(-0.5 * nj @ Lb @ nj)
        return ka * kb / jnp.sqrt(jnp.linalg.det(R)) * jnp.exp(0.5 * z @ RiS @ z)

    Q = jax.vmap(lambda xi: jax.vmap(lambda xj: q(xi, xj))(X))(X)
    return jnp.sum(W * Q)


def test_second_moment_vjp_matches_the_naive_formula_and_finite_differences():
    """The hand-written backward pass of the N x N core (moments.quadratic_exp_sum, which keeps
    only D x D statistics of G = W o Q) against JAX's autodiff of the entry-by-entry formula
    (value to 1e-12, every gradient to 1e-9 relative; for S its symmetric part): in m, S, both lengthscales and signal
    variances, and in W and X (the paths an RBF policy's own moment matching takes), and each
    against central finite differences."""
    from pirem.moments import _second_moment
    k = jax.random.split(jax.random.PRNGKey(21), 6)
    n, D = 13, 3
    W = jax.random.normal(k[0], (n, n))
    X = jax.random.normal(k[1], (n, D))
    ls_a, ls_b = 0.6 + jax.random.uniform(k[2], (D,)), 0.8 + jax.random.uniform(k[3], (D,))
    sf2_a, sf2_b = jnp.asarray(1.3), jnp.asarray(0.7)
    m, S = random_gaussian(k[4], D)
    args = (X, W, ls_a, ls_b, sf2_a, sf2_b, m, S)
    np.testing.assert_allclose(_second_moment(*args), _naive_second_moment(*args), rtol=1e-12)
    for argnums in (range(8), (6, 7), (1,), (0,)):       # all at once, and the policy-gradient case
        got = jax.jit(jax.grad(_second_moment, argnums=tuple(argnums)))(*args)
        want = jax.jit(jax.grad(_naive_second_moment, argnums=tuple(argnums)))(*args)
        for i, g, w in zip(argnums, got, want):
            if i == 7:   # S is symmetric: only the symmetric part of dS is defined
                g, w = 0.5 * (g + g.T), 0.5 * (w + w.T)
            np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(w))))
    for i in range(7):
        def f(x, i=i):
            a = list(args)
            a[i] = x
            return _second_moment(*a)
        _fd_check(f, args[i])
    E = jax.random.normal(k[5], (D, D))        # S along a symmetric direction
    _fd_check(lambda s: _second_moment(*args[:7], S + s * (E + E.T)), jnp.asarray(0.0))
    _, post = random_gp(jax.random.PRNGKey(5))
    m, S0 = random_gaussian(jax.random.PRNGKey(6), 3)

    def f_S(s):
        mean, cov, io = gp_moments(post, m, S0 + s * jnp.diag(jnp.array([1.0, 0.5, 0.2])))
        return jnp.sum(cov) + jnp.sum(io)

    _fd_check(f_S, jnp.asarray(0.01))


def test_second_moments_of_several_pairs_in_one_call_match_each_pair_alone():
    """moments._second_moments takes every output pair in one custom-VJP call (one stacked
    product for all pairs): 3 pairs with their own W, lengthscales and signal variances against
    the naive formula pair by pair, value to 1e-12 and the gradient in (m, S) of a weighted sum
    to 1e-9 relative."""
    from pirem.moments import _second_moments
    k = jax.random.split(jax.random.PRNGKey(22), 6)
    P, n, D = 3, 11, 3
    W = jax.random.normal(k[0], (P, n, n))
    X = jax.random.normal(k[1], (n, D))
    ls_a, ls_b = 0.6 + jax.random.uniform(k[2], (P, D)), 0.8 + jax.random.uniform(k[3], (P, D))
    sf2_a, sf2_b = jnp.array([1.3, 0.7, 1.1]), jnp.array([0.7, 0.9, 1.1])
    m, S = random_gaussian(k[4], D)
    weights = jax.random.normal(k[5], (P,))
    naive = lambda m, S: jnp.stack([_naive_second_moment(X, W[p], ls_a[p], ls_b[p], sf2_a[p], sf2_b[p], m, S)  # noqa: E731
                                    for p in range(P)])
    batched = lambda m, S: _second_moments(X, W, ls_a, ls_b, sf2_a, sf2_b, m, S)  # noqa: E731
    np.testing.assert_allclose(batched(m, S), naive(m, S), rtol=1e-12)
    got = jax.jit(jax.grad(lambda m, S: weights @ batched(m, S), argnums=(0, 1)))(m, S)
    want = jax.jit(jax.grad(lambda m, S: weights @ naive(m, S), argnums=(0, 1)))(m, S)
    for g, w in zip(got, want):
        g, w = (0.5 * (g + g.T), 0.5 * (w + w.T)) if g.ndim == 2 else (g, w)
        np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-12 * float(jnp.max(jnp.abs(w))))


def _fitc(key, m_inducing):
    """A FITC posterior on random_gp's data with the first ``m_inducing`` points as inducing
    inputs (padded to 16 rows, so the inducing mask is exercised), and the full GP."""
    data, full = random_gp(key)
    n_real = int(jnp.sum(data.mask))
    Z = gp.make_data(data.X[:m_inducing], data.Y[:m_inducing], 16 if m_inducing <= 16 else 32)
    params = gp.GPParams(jnp.log(full.lengthscale), 0.5 * jnp.log(full.signal_var),
                         jnp.log(jnp.array([0.05, 0.1])))
    assert n_real == 25
    return data, full, gp.sparse_posterior(data, Z, params), params


def test_sparse_gp_moments_match_monte_carlo_of_the_fitc_predictive():
    """The moment matching on a FITC posterior (12 inducing inputs, 25 points) is exact for
    the FITC predictive distribution: Monte Carlo of its mean and latent variance (gp.predict on
    the same posterior) under x ~ N(m, S), within 4 standard errors."""
    _, _, sparse, _ = _fitc(jax.random.PRNGKey(3), 12)
    m, S = random_gaussian(jax.random.PRNGKey(103), 3)
    mean, cov, io = gp_moments(sparse, m, S)
    assert check_against_monte_carlo(sparse, m, S, mean, cov, io) > -1e-9


def test_sparse_gp_is_the_full_gp_when_every_point_is_inducing():
    """Z = X: FITC is the full GP (Lambda = s_n^2 I), moments equal to 1e-6. (With fewer
    inducing points it is an approximation: on this data, sin(x . [1, 2, 3]), 6 / 12 / 18 of 25
    points give moment errors of 0.57 / 0.25 / 0.39; train.py uses 128.)"""
    data, full, sparse, params = _fitc(jax.random.PRNGKey(4), 25)
    m, S = random_gaussian(jax.random.PRNGKey(104), 3)
    a = gp_moments(full, m, S)
    b = gp_moments(gp.sparse_posterior(data, data, params), m, S)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, atol=1e-6)
