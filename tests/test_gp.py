"""GP: evidence maximisation, masking, jitter."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pirem import gp


def test_evidence_maximisation_recovers_lengthscales():
    """Data drawn from a GP prior with known SE-ARD hyperparameters: the fitted
    lengthscales come back within 35% (150 points; the estimator's own spread at
    this size is ~15%), an irrelevant input gets a long lengthscale, and the
    noise std within 30%."""
    rng = np.random.default_rng(0)
    n, true_ls, sf, sn = 150, np.array([0.5, 1.5]), 1.0, 0.05
    X = rng.uniform(-3, 3, (n, 3))
    K = np.asarray(gp.gram(jnp.asarray(X[:, :2]), jnp.asarray(X[:, :2]), jnp.asarray(true_ls), sf**2))
    f = np.linalg.cholesky(K + 1e-8 * np.eye(n)) @ rng.standard_normal(n)
    y = f + sn * rng.standard_normal(n)
    data = gp.make_data(X, y[:, None], capacity=160)
    params, nle = gp.fit(data, steps=100)
    ls = np.exp(np.asarray(params.log_lengthscale[0]))
    np.testing.assert_allclose(ls[:2], true_ls, rtol=0.35)
    assert ls[2] > 5 * true_ls.max()
    np.testing.assert_allclose(np.exp(float(params.log_noise_std[0])), sn, rtol=0.3)
    assert np.all(np.isfinite(np.asarray(nle)))


def test_padding_changes_nothing():
    """A masked dataset gives the same evidence and predictions as the unpadded one
    (to 1e-5: the Cholesky jitter, sqrt(eps) times the mean diagonal, sees the
    padding's unit diagonal, so the two differ by a jitter of ~1e-8)."""
    rng = np.random.default_rng(1)
    X, Y = rng.standard_normal((20, 2)), rng.standard_normal((20, 2))
    small, big = gp.make_data(X, Y, 20), gp.make_data(X, Y, 64)
    p = gp.init_params(small)
    args = (p.log_lengthscale[0], p.log_signal_std[0], p.log_noise_std[0])
    np.testing.assert_allclose(gp.neg_log_evidence_1d(small.X, small.Y[:, 0], small.mask, *args),
                               gp.neg_log_evidence_1d(big.X, big.Y[:, 0], big.mask, *args), rtol=1e-5)
    x = jnp.array([0.3, -0.1])
    for a, b in zip(gp.predict(gp.posterior(small, p), x), gp.predict(gp.posterior(big, p), x)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-9)


def test_cholesky_jitter_escalates_instead_of_nan():
    """Duplicate inputs with (almost) no noise make K singular: the jitter ladder
    still yields a finite factor, finite evidence and a finite fit."""
    x = np.linspace(0, 1, 10)[:, None]
    X = np.concatenate([x, x])                      # every point twice
    K = gp.gram(jnp.asarray(X), jnp.asarray(X), jnp.array([0.3]), 1.0)
    assert not np.all(np.isfinite(np.asarray(jnp.linalg.cholesky(K - 1e-9 * jnp.eye(20)))))
    L = gp.safe_cholesky(K - 1e-9 * jnp.eye(20))
    assert np.all(np.isfinite(np.asarray(L)))
    Y = np.sin(3 * X)
    params, nle = gp.fit(gp.make_data(X, Y, 32), steps=30)
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree.leaves(params))
    assert np.all(np.isfinite(np.asarray(nle)))


def test_capacity_doubles():
    assert [gp.capacity_for(n, 64) for n in (1, 64, 65, 200, 257)] == [64, 64, 128, 256, 512]


def test_gp_subset_caps_the_data_evenly_over_all_rollouts():
    from pirem.dataset import gp_subset

    X = np.arange(300.0)[:, None]
    Y = 2 * X
    Xs, Ys = gp_subset(X, Y, 128)
    assert len(Xs) == 128 and Xs[0, 0] == 0 and Xs[-1, 0] == 299
    np.testing.assert_array_equal(Ys, 2 * Xs)
    assert np.max(np.diff(Xs[:, 0])) <= 3                    # no rollout left out
    X2, _ = gp_subset(X[:100], Y[:100], 128)
    assert len(X2) == 100                                    # under the cap: all of it


@pytest.mark.parametrize("case", ["duplicates", "constant_targets", "huge_scale", "single_point"])
def test_fit_never_returns_nan_on_degenerate_data(case):
    """Evidence maximisation on data that breaks a naive GP: repeated inputs (a singular Gram
    matrix), targets with no variance, inputs and targets at 1e6, one point. The hyperparameters,
    the posterior and its predictions stay finite."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(20, 3))
    Y = np.sin(X[:, :2])
    if case == "duplicates":
        X = np.repeat(X[:5], 4, axis=0)
        Y = np.repeat(Y[:5], 4, axis=0)
    elif case == "constant_targets":
        Y = np.zeros_like(Y)
    elif case == "huge_scale":
        X, Y = 1e6 * X, 1e6 * Y
    else:
        X, Y = X[:1], Y[:1]
    data = gp.make_data(X, Y, 64)
    params, nle = gp.fit(data, steps=30)
    post = gp.posterior(data, params)
    mean, var = gp.predict(post, jnp.asarray(X[0]))
    for a in (*params, nle, post.beta, post.iK, mean, var):
        assert np.all(np.isfinite(np.asarray(a))), case


@pytest.mark.slow
def test_fit_on_two_threads_is_fit():
    """gp.fit_parallel (what train.py uses: one output per call over the CPU's threads) returns
    gp.fit's hyperparameters and evidence, on masked data, to 1e-10."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(8))
    X = jax.random.normal(k1, (30, 3))
    Y = jnp.stack([jnp.sin(X[:, 0]), X[:, 1] * X[:, 2], jnp.cos(X[:, 2])], axis=1)
    data = gp.make_data(X, Y + 0.05 * jax.random.normal(k2, Y.shape), capacity=32)
    want = gp.fit(data, steps=30)
    got = gp.fit_parallel(data, steps=30, workers=2)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
