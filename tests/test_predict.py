"""The long-term residual prediction (eq. 11) and the expected return (eq. 12)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pirem import gp, policy
from pirem.predict import Nominal, expected_return, propagate
from pirem.types import Gaussian


def _setup(H=12, n_u=1):
    rng = np.random.default_rng(0)
    d = 2
    X = rng.standard_normal((30, 2 * (d + n_u)))
    Y = 0.05 * np.stack([np.sin(X[:, 2]), np.cos(X[:, 0]) * X[:, 3]], 1)
    data = gp.make_data(X, Y, 32)
    post = gp.posterior(data, gp.init_params(data))
    t = np.linspace(0, 1, H + 1)
    ua = np.stack([np.sin((k + 1) * t[:-1]) for k in range(n_u)], 1)
    nominal = Nominal(jnp.asarray(np.stack([2.5 * t, np.ones_like(t)], 1)), jnp.asarray(ua))
    params = policy.init_params(jax.random.PRNGKey(1), jnp.zeros(d), jnp.array([2.0, 3.0]), 8, n_u)
    dx0 = Gaussian(jnp.zeros(d), 1e-4 * jnp.eye(d))
    return post, nominal, params, dx0


@pytest.mark.parametrize("n_u", [1, 2])
def test_expected_return_gradient_matches_finite_differences(n_u):
    """d J / d (policy targets, lengthscales) through the whole horizon, central
    differences with step 1e-5: agreement to 1e-5 relative (float64); one actuator and two
    (whose controls' covariance and cross-covariances enter the residual GP's input)."""
    post, nominal, params, dx0 = _setup(n_u=n_u)
    goal, width, u_max = jnp.array([np.pi, 0.0]), jnp.asarray(0.35), jnp.array([5.0, 2.0][:n_u])

    def J(targets, log_ls):
        return expected_return(params._replace(targets=targets, log_lengthscale=log_ls),
                               post, nominal, dx0, goal, width, u_max)

    g_t, g_l = jax.jit(jax.grad(J, argnums=(0, 1)))(params.targets, params.log_lengthscale)
    J = jax.jit(J)            # one compilation for the finite differences
    eps = 1e-5
    for i, j in np.ndindex(*params.targets.shape):
        e = jnp.zeros_like(params.targets).at[i, j].set(eps)
        fd = (J(params.targets + e, params.log_lengthscale) - J(params.targets - e, params.log_lengthscale)) / (2 * eps)
        np.testing.assert_allclose(g_t[i, j], fd, rtol=1e-5, atol=1e-9)
    for i in range(2):
        e = jnp.zeros(2).at[i].set(eps)
        fd = (J(params.targets, params.log_lengthscale + e) - J(params.targets, params.log_lengthscale - e)) / (2 * eps)
        np.testing.assert_allclose(g_l[i], fd, rtol=1e-5, atol=1e-9)


def test_prediction_covariances_stay_symmetric_positive():
    post, nominal, params, dx0 = _setup()
    pred = propagate(params, post, nominal, dx0, jnp.array([np.pi, 0.0]), jnp.asarray(0.35), jnp.asarray(5.0))
    cov = np.asarray(pred.cov)
    np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2), atol=1e-12)
    assert np.all(np.linalg.eigvalsh(cov) > -1e-12)
    assert np.all((np.asarray(pred.cost) >= 0) & (np.asarray(pred.cost) <= 1))


# --- The PILCO baseline's prediction -----------------------------------------------------

def _pilco_setup(n=40, d=3):
    """A 3-output dynamics GP on inputs (x, u), x in R^3 (E = 3 exercises every
    symmetric pair of the output covariance)."""
    rng = np.random.default_rng(2)
    X = rng.standard_normal((n, d + 1))
    Y = 0.3 * np.stack([np.sin(X[:, 0] + X[:, 3]), np.cos(X[:, 1]) * X[:, 2], X[:, 0] * X[:, 1]], 1)
    Y = Y + 0.02 * rng.standard_normal(Y.shape)
    data = gp.make_data(X, Y, 48)
    params = gp.init_params(data)
    params = params._replace(log_noise_std=jnp.log(jnp.array([0.05, 0.1, 0.08])))
    return gp.posterior(data, params)


def test_pilco_step_matches_monte_carlo():
    """One step x' = x + f(x, u) with u = 0 (zero policy targets, so u is exact)
    and x ~ N(m, S): the moment-matched mean and covariance of x' are exact, so
    2e5 samples of x and of the GP's predictive f must agree within 4 standard errors."""
    from pirem.predict import propagate_state

    post = _pilco_setup()
    d = 3
    m = jnp.array([0.2, -0.3, 0.4])
    A = 0.35 * np.random.default_rng(3).standard_normal((d, d))
    S = jnp.asarray(A @ A.T + 0.05 * np.eye(d))
    params = policy.init_params(jax.random.PRNGKey(0), jnp.zeros(d), jnp.ones(d), 5)
    params = params._replace(targets=jnp.zeros_like(params.targets))
    pred = propagate_state(params, post, Gaussian(m, S), jnp.zeros(d), jnp.asarray(1.0), jnp.asarray(2.0), 1)

    rng = np.random.default_rng(4)
    xs = rng.multivariate_normal(np.asarray(m), np.asarray(S), size=200_000)
    z = np.concatenate([xs, np.zeros((len(xs), 1))], 1)
    mean_f, var_f = jax.vmap(lambda zz: gp.predict(post, zz))(jnp.asarray(z))
    f = np.asarray(mean_f) + np.sqrt(np.maximum(np.asarray(var_f), 0)) * rng.standard_normal(mean_f.shape)
    x1 = xs + f
    n = len(x1)
    mc_mean = x1.mean(0)
    c = x1 - mc_mean
    mc_cov = c.T @ c / n
    se_mean = x1.std(0) / np.sqrt(n)
    se_cov = np.std(c[:, :, None] * c[:, None, :], axis=0) / np.sqrt(n)
    assert np.all(np.abs(np.asarray(pred.mean[1]) - mc_mean) <= 4 * se_mean + 1e-9)
    assert np.all(np.abs(np.asarray(pred.cov[1]) - mc_cov) <= 4 * se_cov + 1e-9)


def test_pilco_expected_return_gradient_matches_finite_differences():
    """d J / d (policy targets) through 10 steps of PILCO's prediction, central
    differences with step 1e-5: agreement to 1e-5 relative."""
    from pirem.predict import expected_return_state

    post = _pilco_setup()
    d = 3
    params = policy.init_params(jax.random.PRNGKey(5), jnp.zeros(d), jnp.ones(d), 6)
    x0 = Gaussian(jnp.array([0.1, 0.0, -0.1]), 1e-3 * jnp.eye(d))
    goal, width, u_max = jnp.array([1.0, 0.0, 0.5]), jnp.asarray(0.8), jnp.asarray(2.0)

    def J(targets):
        return expected_return_state(params._replace(targets=targets), post, x0, goal, width, u_max, 10)

    g = jax.jit(jax.grad(J))(params.targets)
    J = jax.jit(J)            # one compilation for the finite differences
    eps = 1e-5
    for i in range(params.targets.shape[0]):
        e = jnp.zeros_like(params.targets).at[i].set(eps)
        fd = (J(params.targets + e) - J(params.targets - e)) / (2 * eps)
        np.testing.assert_allclose(g[i], fd, rtol=1e-5, atol=1e-9)


def test_linearized_prior_mean_step_matches_monte_carlo():
    """One step of PI-REM's prediction with the residual GP's linearised prior mean
    (gp.prior_mean = linearized): Delta x' = Delta x + L (Delta x, Delta u) + g(z), Delta x ~
    N(m, S), u exact (zero policy targets, so Delta u = -u^a). The moments of the linear part and
    its cross-covariances with g are exact, so 2e5 samples of Delta x and of the GP's predictive g
    agree within 4 standard errors."""
    post, nominal, params, _ = _setup(H=1)
    d = 2
    lin = jnp.asarray(0.4 * np.random.default_rng(7).standard_normal((1, d, d + 1)))
    nominal = nominal._replace(lin=lin)
    params = params._replace(targets=jnp.zeros_like(params.targets))
    m, S = jnp.array([0.3, -0.5]), jnp.array([[0.09, 0.03], [0.03, 0.16]])
    pred = propagate(params, post, nominal, Gaussian(m, S), jnp.array([np.pi, 0.0]), jnp.asarray(0.35),
                     jnp.asarray([5.0]))
    rng = np.random.default_rng(8)
    dx = rng.multivariate_normal(np.asarray(m), np.asarray(S), size=200_000)
    xa, ua = np.asarray(nominal.xa[0]), np.asarray(nominal.ua[0])
    du = np.broadcast_to(-ua, (len(dx), 1))
    z = np.concatenate([np.broadcast_to(xa, dx.shape), np.broadcast_to(ua, du.shape), dx, du], 1)
    mean_g, var_g = jax.vmap(lambda zz: gp.predict(post, zz))(jnp.asarray(z))
    g = np.asarray(mean_g) + np.sqrt(np.maximum(np.asarray(var_g), 0)) * rng.standard_normal(mean_g.shape)
    x1 = dx + np.concatenate([dx, du], 1) @ np.asarray(lin[0]).T + g
    n, c = len(x1), x1 - x1.mean(0)
    se_cov = np.std(c[:, :, None] * c[:, None, :], axis=0) / np.sqrt(n)
    assert np.all(np.abs(np.asarray(pred.mean[1]) - x1.mean(0)) <= 4 * x1.std(0) / np.sqrt(n) + 1e-9)
    assert np.all(np.abs(np.asarray(pred.cov[1]) - c.T @ c / n) <= 4 * se_cov + 1e-9)


def test_linearized_prior_mean_gradient_matches_finite_differences():
    """d J / d (policy targets) with the linearised prior mean, central differences (1e-5)."""
    post, nominal, params, dx0 = _setup()
    lin = jnp.asarray(0.2 * np.random.default_rng(9).standard_normal((nominal.ua.shape[0], 2, 3)))
    nominal = nominal._replace(lin=lin)
    goal, width, u_max = jnp.array([np.pi, 0.0]), jnp.asarray(0.35), jnp.array([5.0])
    J = jax.jit(lambda t: expected_return(params._replace(targets=t), post, nominal, dx0, goal, width, u_max))
    g = jax.jit(jax.grad(lambda t: expected_return(params._replace(targets=t), post, nominal, dx0, goal, width,
                                                   u_max)))(params.targets)
    eps = 1e-5
    for i in range(params.targets.shape[0]):
        e = jnp.zeros_like(params.targets).at[i, 0].set(eps)
        np.testing.assert_allclose(g[i, 0], (J(params.targets + e) - J(params.targets - e)) / (2 * eps),
                                   rtol=1e-5, atol=1e-9)
