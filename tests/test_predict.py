"""The long-term residual prediction (eq. 11) and the expected return (eq. 12)."""
import jax
import jax.numpy as jnp
import numpy as np

from pirem import gp, policy
from pirem.predict import Nominal, expected_return, propagate
from pirem.types import Gaussian


def _setup(H=12):
    rng = np.random.default_rng(0)
    d = 2
    X = rng.standard_normal((30, 2 * d + 2))
    Y = 0.05 * np.stack([np.sin(X[:, 2]), np.cos(X[:, 0]) * X[:, 3]], 1)
    data = gp.make_data(X, Y, 32)
    post = gp.posterior(data, gp.init_params(data))
    t = np.linspace(0, 1, H + 1)
    nominal = Nominal(jnp.asarray(np.stack([2.5 * t, np.ones_like(t)], 1)), jnp.asarray(np.sin(t[:-1])))
    params = policy.init_params(jax.random.PRNGKey(1), jnp.zeros(d), jnp.array([2.0, 3.0]), 8)
    dx0 = Gaussian(jnp.zeros(d), 1e-4 * jnp.eye(d))
    return post, nominal, params, dx0


def test_expected_return_gradient_matches_finite_differences():
    """d J / d (policy targets, lengthscales) through the whole horizon, central
    differences with step 1e-5: agreement to 1e-5 relative (float64)."""
    post, nominal, params, dx0 = _setup()
    goal, width, u_max = jnp.array([np.pi, 0.0]), jnp.asarray(0.35), jnp.asarray(5.0)

    def J(targets, log_ls):
        return expected_return(params._replace(targets=targets, log_lengthscale=log_ls),
                               post, nominal, dx0, goal, width, u_max)

    g_t, g_l = jax.grad(J, argnums=(0, 1))(params.targets, params.log_lengthscale)
    eps = 1e-5
    for i in range(params.targets.shape[0]):
        e = jnp.zeros_like(params.targets).at[i].set(eps)
        fd = (J(params.targets + e, params.log_lengthscale) - J(params.targets - e, params.log_lengthscale)) / (2 * eps)
        np.testing.assert_allclose(g_t[i], fd, rtol=1e-5, atol=1e-9)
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
