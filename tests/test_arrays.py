"""pirem.arrays and pirem.draws make device arrays and draws with no compiled program: the JAX
compile log's events are counted around them (a fresh shape each, so no cache can hide one)."""
import jax
import jax.numpy as jnp
import numpy as np
from jax import monitoring

from pirem import arrays, draws, policy

_compiles = []
monitoring.register_event_duration_secs_listener(
    lambda event, duration, **kw: _compiles.append(event) if event == "/jax/core/compile/backend_compile_duration"
    else None)


def _programs_compiled(fn):
    before = len(_compiles)
    out = fn()
    jax.block_until_ready(out)
    return len(_compiles) - before, out


def test_device_keeps_values_and_dtypes_and_compiles_nothing():
    a = np.arange(21.0).reshape(3, 7) / 7
    n, d = _programs_compiled(lambda: arrays.device(a))
    assert n == 0 and isinstance(d, jax.Array) and d.dtype == jnp.float64
    np.testing.assert_array_equal(np.asarray(d), a)
    assert arrays.device([1, 2], np.float64).dtype == jnp.float64
    assert arrays.device(d) is d
    n, t = _programs_compiled(lambda: arrays.tree({"x": np.ones((2, 9)), "y": 3.0}))
    assert n == 0 and t["x"].shape == (2, 9) and float(t["y"]) == 3.0


def test_host_draws_and_stacked_policies_compile_nothing():
    key = jax.random.PRNGKey(5)
    jax.block_until_ready(key)
    n, _ = _programs_compiled(lambda: draws.normal(key, (3, 11, 2)))
    assert n == 0
    n, p = _programs_compiled(lambda: policy.init_params(key, np.zeros(2), np.ones(2), 13, 1, n=3))
    assert n == 0 and p.centers.shape == (3, 13, 2)
    n, _ = _programs_compiled(lambda: policy.perturbed(policy.PolicyParams(*(np.asarray(a)[0] for a in p)), key, 5, 0.1))
    assert n == 0
