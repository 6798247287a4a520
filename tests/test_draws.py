"""pirem.draws: host-side draws from a JAX key are deterministic per key, independent across
keys, and standard normal (moments against their sampling error)."""
import jax
import numpy as np
import pytest

from pirem import draws, pia_opt, policy
from pirem.types import TaskArrays


def test_the_same_key_gives_the_same_draws_and_other_keys_others():
    k = jax.random.PRNGKey(3)
    np.testing.assert_array_equal(draws.normal(k, (5, 2)), draws.normal(k, (5, 2)))
    np.testing.assert_array_equal(draws.normal(k, (4,)), draws.normal(jax.random.key(3), (4,)))  # typed keys alike
    others = [draws.normal(jax.random.fold_in(k, i), (1000,)) for i in range(3)]
    assert abs(np.corrcoef(others)[np.triu_indices(3, 1)]).max() < 4 / np.sqrt(1000)


def test_the_draws_are_standard_normal_to_sampling_error():
    z = draws.normal(jax.random.PRNGKey(0), (200_000,))
    assert z.dtype == np.float64
    assert abs(z.mean()) < 4 / np.sqrt(z.size) and abs(z.var() - 1) < 4 * np.sqrt(2 / z.size)


def test_a_traced_key_is_refused():
    with pytest.raises(TypeError, match="concrete key"):
        jax.jit(lambda k: draws.normal(k, (2,)))(jax.random.PRNGKey(0))


def test_stacked_policies_and_start_draws_have_their_stated_spread():
    start, spread = np.array([1.0, -2.0]), np.array([0.5, 3.0])
    p = policy.init_params(jax.random.PRNGKey(1), start, spread, 400, 2, n=50)
    assert p.centers.shape == (50, 400, 2) and p.targets.shape == (50, 400, 2) and p.log_lengthscale.shape == (50, 2)
    c = np.asarray(p.centers).reshape(-1, 2)
    assert (abs(c.mean(0) - start) < 4 * spread / np.sqrt(len(c))).all()
    np.testing.assert_allclose(c.std(0), spread, rtol=0.02)
    np.testing.assert_allclose(np.asarray(p.log_lengthscale), np.broadcast_to(np.log(spread), (50, 2)))
    task = TaskArrays(start, start, np.ones(2), np.ones(1))
    x0s, noise = pia_opt.start_draws(jax.random.PRNGKey(2), task, 20_000, np.array([0.1, 0.2]), 3, np.array([0.01, 0.02]))
    np.testing.assert_allclose(np.asarray(x0s).std(0), [0.1, 0.2], rtol=0.03)
    np.testing.assert_allclose(np.asarray(noise).reshape(-1, 2).std(0), [0.01, 0.02], rtol=0.02)
