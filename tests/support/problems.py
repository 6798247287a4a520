"""Small random problems shared by the tests."""
import jax
import jax.numpy as jnp
import numpy as np

from pirem import learn, policy
from pirem.predict import Nominal
from pirem.types import Gaussian


def small_pirem_problem(seed: int, n: int, d: int = 2, H: int = 20):
    """Random residual-GP data (n points, D = 2 (d + 1) inputs) and a small PI-REM problem."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 2 * (d + 1)))
    Y = np.sin(X[:, :d])
    nominal = Nominal(jnp.zeros((H + 1, d)), jnp.zeros((H, 1)))
    task = learn.TaskArrays(jnp.zeros(d), jnp.array([np.pi, 0.0]), jnp.asarray(0.5), jnp.asarray(5.0))
    params = policy.init_params(jax.random.PRNGKey(0), jnp.zeros(d), jnp.ones(d), 10)
    start = Gaussian(jnp.zeros(d), 1e-4 * jnp.eye(d))
    return X, Y, nominal, task, params, start
