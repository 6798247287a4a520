"""Algorithm 1, lines 5-6: the GP's training data from real rollouts, and the GP fitted to it.

PI-REM's data is the residual of eq. (7) against the nominal trajectory; PILCO's is the full
dynamics. Either way the GP sees at most ``gp.max_points`` points for evidence maximisation,
and past them (with ``gp.sparse``) a FITC posterior over all the data, so that the
prediction keeps one size and nothing recompiles as data grows.
"""
from __future__ import annotations

import numpy as np

from pirem import config, gp, learn, plant as plants
from pirem.predict import Nominal, dynamics_gp_input, residual_gp_input


def residual_data(traj: plants.Trajectory, nominal: Nominal):
    """GP training set of eq. (7) from one real rollout: inputs (x^a_t, u^a_t, Delta_t),
    targets Delta x_{t+1} - Delta x_t, t = 0..n-1 (n = steps completed), less the nominal's
    linearisation L_t (Delta x_t, Delta u_t) where it has one (``gp.prior_mean = linearized``)."""
    n = traj.u.shape[0]
    xa, ua = np.asarray(nominal.xa), np.asarray(nominal.ua)
    dx = traj.x_meas - xa[: n + 1]
    du = traj.u - ua[:n]
    X = np.asarray(residual_gp_input(xa[:n], ua[:n], dx[:n], du))
    Y = dx[1:] - dx[:-1]
    if nominal.lin is not None:   # the GP learns what the linearised approximate model leaves
        Y = Y - np.einsum("tij,tj->ti", np.asarray(nominal.lin)[:n], np.concatenate([dx[:n], du], axis=1))
    return X, Y


def dynamics_data(traj: plants.Trajectory, nominal: Nominal | None = None):
    """PILCO's training set from one real rollout: inputs (x_t, u_t), targets
    x_{t+1} - x_t, t = 0..n-1, on the measured (noisy) states (``nominal`` is not used)."""
    n = traj.u.shape[0]
    X = np.asarray(dynamics_gp_input(traj.x_meas[:n], traj.u))
    return X, traj.x_meas[1:n + 1] - traj.x_meas[:n]


def gp_subset(X, Y, max_points: int):
    """All the data, or ``max_points`` of it evenly spaced over every rollout so far.

    The moment-matched prediction costs O(E^2 n^2 D) per step (exp-bound: ~5 ns per
    element of each n x n matrix on this CPU), so past ~128 points it dominates a run.
    These points are the sparse GP's inducing inputs (``gp.sparse``, the default) or,
    without it, the only data the GP sees. The same rule applies to every method."""
    n = len(X)
    if n <= max_points:
        return X, Y
    idx = np.unique(np.round(np.linspace(0, n - 1, max_points)).astype(int))
    return X[idx], Y[idx]


def uses_sparse_gp(cfg: config.GP, n_points: int) -> bool:
    """Past ``cfg.max_points`` (and with ``cfg.sparse``), the GP is FITC over all the data."""
    return cfg.sparse and n_points > cfg.max_points


def fit_gp(X, Y, cfg: config.GP):
    """Algorithm 1, line 6: the GP on every rollout's data so far, (posterior, hyperparameters).
    Evidence maximisation on at most ``cfg.max_points`` (:func:`gp_subset`); past them (with
    ``cfg.sparse``) FITC over all the data, the subset as inducing inputs and its hyperparameters,
    so the prediction keeps the subset's size (no recompilation)."""
    X_fit, Y_fit = gp_subset(X, Y, cfg.max_points)
    data = gp.make_data(X_fit, Y_fit, gp.capacity_for(len(X_fit), cfg.min_capacity))
    post, hyper, _ = learn.fit_model(data, cfg.steps)
    if uses_sparse_gp(cfg, len(X)):
        every = gp.make_data(X, Y, gp.capacity_for(len(X), cfg.min_capacity))
        post = gp.sparse_posterior(every, data, hyper)
    return post, hyper


def append(X, Y, more):
    """(X, Y) with one more rollout's (X, Y) ``more`` stacked below (X None: no data yet)."""
    X_new, Y_new = more
    if X is None:
        return X_new, Y_new
    return np.concatenate([X, X_new]), np.concatenate([Y, Y_new])
