"""Nothing recompiles as data grows: the GP data set has a fixed capacity with a mask (doubled
when full), so three successive rollouts' worth of data within one capacity reuse the compiled
GP fit, posterior and policy-optimisation chunk; the next doubling compiles once more."""

import jax
import pytest
from support.problems import small_pirem_problem as _problem

from pirem import gp, learn


def _sizes():
    return (gp.fit._cache_size(), gp.posterior._cache_size(), learn._improve_chunk._cache_size())


@pytest.mark.slow
def test_three_rollouts_of_data_compile_each_phase_once():
    X, Y, nominal, task, params, start = _problem(seed=0, n=200)

    def one_rollout(n):
        data = gp.make_data(X[:n], Y[:n], gp.capacity_for(n, 64))
        post, _, _ = learn.fit_model(data, 5)
        learn.improve_policy(params, post, nominal, start, task, iters=2, lr=0.01, chunk=2, progress=False)

    one_rollout(21)                 # the first rollout's data (H + 1 points): compiles
    after_first = _sizes()
    one_rollout(42)                 # two rollouts, same capacity 64
    one_rollout(63)                 # three rollouts, same capacity 64
    assert _sizes() == after_first, (after_first, _sizes())
    one_rollout(84)                 # capacity doubles to 128: one more compilation of each
    assert _sizes() == tuple(s + 1 for s in after_first), (after_first, _sizes())


def test_past_the_cap_the_sparse_gp_keeps_the_policy_search_compiled():
    """Beyond gp_max_points (here 64) train.py fits the subset and builds a FITC posterior over
    all the data with the subset as inducing inputs: the policy-optimisation chunk sees the
    subset's size, so it does not compile again however the data grows (only the FITC
    posterior compiles, once per doubling of the data's capacity)."""
    X, Y, nominal, task, params, start = _problem(seed=1, n=300)
    D = X.shape[1]
    from pirem.dataset import gp_subset

    def one_rollout(n):
        Xs, Ys = gp_subset(X[:n], Y[:n], 64)
        sub = gp.make_data(Xs, Ys, 64)
        _, hyper, _ = learn.fit_model(sub, 5)
        post = gp.sparse_posterior(gp.make_data(X[:n], Y[:n], gp.capacity_for(n, 64)), sub, hyper)
        assert post.X.shape == (64, D)
        learn.improve_policy(params, post, nominal, start, task, iters=2, lr=0.01, chunk=2, progress=False)

    one_rollout(84)
    chunk0, sparse0 = learn._improve_chunk._cache_size(), gp.sparse_posterior._cache_size()
    one_rollout(126)                 # same data capacity (128)
    assert (learn._improve_chunk._cache_size(), gp.sparse_posterior._cache_size()) == (chunk0, sparse0)
    one_rollout(300)                 # capacity 512: the posterior compiles once more, the chunk never
    assert learn._improve_chunk._cache_size() == chunk0
    assert gp.sparse_posterior._cache_size() == sparse0 + 1


@pytest.mark.slow
def test_the_restarts_program_compiles_once_for_every_rollout_within_a_capacity():
    """The same for the policy improvement from several starts (Config.improve_restarts): new data of
    the same capacity reuses it; the next doubling compiles it once more."""
    X, Y, nominal, task, params, start = _problem(seed=0, n=200)

    def one_rollout(n):
        post, _, _ = learn.fit_model(gp.make_data(X[:n], Y[:n], gp.capacity_for(n, 64)), 5)
        learn.improve_policy(params, post, nominal, start, task, iters=2, lr=0.01, chunk=2, progress=False,
                             restarts=3, key=jax.random.PRNGKey(n))

    one_rollout(21)
    size = learn._improve_restarts_chunk._cache_size()
    one_rollout(42)
    one_rollout(63)
    assert learn._improve_restarts_chunk._cache_size() == size
    one_rollout(84)
    assert learn._improve_restarts_chunk._cache_size() == size + 1
