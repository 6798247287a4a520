r"""Long-term prediction of the residual state and the expected return (Sec. 2.3).

PI-REM propagates the residual :math:`\Delta x_t = x^r_t - x^a_t` around the
nominal trajectory :math:`(x^a_t, u^a_t)` of :math:`\pi^a` on the approximate
model (computed once, offline). At each step

1. :math:`x^r_t \sim \mathcal N(x^a_t + \mu_t, \Sigma_t)`; the policy's moments give
   :math:`u^r_t` and :math:`\mathrm{cov}(x^r_t, u^r_t)`, hence the joint Gaussian of
   :math:`\Delta_t = (\Delta x_t, \Delta u_t)`, :math:`\Delta u_t = u^r_t - u^a_t`;
2. the residual GP (eq. 7) is moment-matched at the input
   :math:`(\tilde x^a_t, \Delta_t)` (the nominal part is deterministic), giving
   :math:`\mu^\Delta, \Sigma^\Delta` and :math:`\mathrm{cov}(\Delta x_t, y_t)`;
3. eq. (11): :math:`\mu_{t+1} = \mu_t + \mu^\Delta`,
   :math:`\Sigma_{t+1} = \Sigma_t + \Sigma^\Delta + \mathrm{cov}(\Delta x_t, y_t) + \mathrm{cov}(y_t, \Delta x_t)`;
4. eq. (12): the expected saturating cost of
   :math:`x^r_{t+1} = x^a_{t+1} + \Delta x_{t+1}`, i.e. of :math:`\Delta x_{t+1}` against
   the precomputed target :math:`\Delta x_{g,t+1} = x_g - x^a_{t+1}`.

The horizon is a ``lax.scan``; everything is differentiable in the policy parameters.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from pirem import policy
from pirem.cost import expected_saturating_cost
from pirem.moments import gp_moments, second_moment_weights
from pirem.types import Gaussian, GPPosterior, PolicyParams


class Nominal(NamedTuple):
    """The approximate model's trajectory under pi^a. xa: (N+1, d), ua: (N, n_u). lin: None (eq.
    7: the residual GP has a zero prior mean), or (N, d, d + n_u), the approximate model's
    linearisation along it, [A_t - I, B_t] with A_t = df^a/dx and B_t = df^a/du at (x^a_t, u^a_t),
    the residual GP's prior mean (``gp.prior_mean = linearized``: :func:`linear_step`)."""

    xa: jnp.ndarray
    ua: jnp.ndarray
    lin: jnp.ndarray | None = None


class Prediction(NamedTuple):
    """Predicted residual Delta x_t, t = 0..N (mean (N+1, d), cov (N+1, d, d)),
    expected cost per step (N+1,), predicted controls' means and variances (N, n_u)."""

    mean: jnp.ndarray
    cov: jnp.ndarray
    cost: jnp.ndarray
    u_mean: jnp.ndarray
    u_var: jnp.ndarray


def residual_gp_input(xa, ua, dx, du):
    """The GP input of eq. (7), z = (x^a, u^a, Delta x, Delta u): states (d,) and controls
    (n_u,), or (N, d) and (N, n_u)."""
    return jnp.concatenate([xa, ua, dx, du], axis=-1)


def _state_action_cov(Sigma, c_xu, u_cov):
    """cov of (x, u) from cov(x) (d, d), cov(x, u) (d, n_u) and cov(u) (n_u, n_u)."""
    return jnp.block([[Sigma, c_xu], [c_xu.T, u_cov]])


def _add_increment(mu, Sigma, y_mean, y_cov, c_x_y):
    """Eq. (11): moments of x + y from those of x, y and cov(x, y)."""
    Sigma_next = Sigma + y_cov + c_x_y + c_x_y.T
    return mu + y_mean, 0.5 * (Sigma_next + Sigma_next.T)


def _prediction(start: Gaussian, c0, scanned) -> Prediction:
    """Prepend t = 0 to the scanned (mean, cov, cost, u_mean, u_var) of t = 1..N."""
    mus, Sigmas, costs, u_mean, u_var = scanned
    return Prediction(
        mean=jnp.concatenate([start.mean[None], mus]),
        cov=jnp.concatenate([start.cov[None], Sigmas]),
        cost=jnp.concatenate([c0[None], costs]),
        u_mean=u_mean,
        u_var=u_var,
    )


def _linear_increment(lin, delta_mean, joint, y_mean, y_cov, io_delta, d: int):
    r"""The increment :math:`L_t \delta_t + g(z_t)` of the residual GP with its linearised prior
    mean (``gp.prior_mean = linearized``): :math:`\delta_t = (\Delta x_t, \Delta u_t) \sim
    \mathcal N(` ``delta_mean``, ``joint`` :math:`)`, g the GP of what the linearisation leaves,
    with moments ``y_mean``, ``y_cov`` and cov(delta, g) ``io_delta`` (d + n_u, d). L_t delta is
    linear in the Gaussian delta, so its moments and cross-covariances are exact. Returns the
    increment's mean, covariance and cov(Delta x_t, increment)."""
    c = lin @ io_delta
    mean = lin @ delta_mean + y_mean
    cov = lin @ joint @ lin.T + y_cov + c + c.T
    return mean, cov, joint[:d, :] @ lin.T + io_delta[:d, :]


def propagate(pi: PolicyParams | GPPosterior, post: GPPosterior, nominal: Nominal, dx0: Gaussian,
              goal, width, u_max) -> Prediction:
    """Moment-matched long-term prediction of Delta x over the nominal horizon, under the policy
    ``pi`` (its parameters or its posterior form: :func:`pirem.policy.posterior_form`)."""
    pi = policy.posterior_form(pi)
    d, n_u = dx0.mean.shape[0], nominal.ua.shape[-1]
    weights = second_moment_weights(post)      # fixed over the horizon: once, outside the scan

    def step(carry, inp):
        mu, Sigma = carry
        xa, ua, xa_next, lin = inp
        u_mean, u_cov, c_xu = policy.action_moments(pi, xa + mu, Sigma, u_max)
        joint = _state_action_cov(Sigma, c_xu, u_cov)
        z_mean = residual_gp_input(xa, ua, mu, u_mean - ua)
        k = d + n_u                              # (x^a, u^a) are deterministic: (Delta x, Delta u) from k on
        z_cov = jnp.zeros((2 * k, 2 * k)).at[k:, k:].set(joint)
        y_mean, y_cov, io = gp_moments(post, z_mean, z_cov, weights=weights)
        if lin is None:                          # eq. (7): the GP's prior mean is zero
            mu_next, Sigma_next = _add_increment(mu, Sigma, y_mean, y_cov, io[k: k + d, :])
        else:
            inc = _linear_increment(lin, jnp.concatenate([mu, u_mean - ua]), joint, y_mean, y_cov, io[k:, :], d)
            mu_next, Sigma_next = _add_increment(mu, Sigma, *inc)
        cost = expected_saturating_cost(xa_next + mu_next, Sigma_next, goal, width)
        return (mu_next, Sigma_next), (mu_next, Sigma_next, cost, u_mean, jnp.diag(u_cov))

    xs = (nominal.xa[:-1], nominal.ua, nominal.xa[1:], nominal.lin)
    _, scanned = jax.lax.scan(step, (dx0.mean, dx0.cov), xs)
    c0 = expected_saturating_cost(nominal.xa[0] + dx0.mean, dx0.cov, goal, width)
    return _prediction(dx0, c0, scanned)


def expected_return(params, post, nominal, dx0, goal, width, u_max):
    """J^pi(theta) = sum_{t=0}^N E[c(x_t)] (eq. 1) under the residual prediction."""
    return jnp.sum(propagate(params, post, nominal, dx0, goal, width, u_max).cost)


# --- The PILCO baseline: a GP of the full dynamics --------------------------------------

def dynamics_gp_input(x, u):
    """PILCO's GP input (x_t, u_t); its targets are x_{t+1} - x_t. x: (d,), u: (n_u,), or (N, d)
    and (N, n_u)."""
    return jnp.concatenate([x, jnp.asarray(u)], axis=-1)


def propagate_state(pi: PolicyParams | GPPosterior, post: GPPosterior, x0: Gaussian, goal, width, u_max,
                    horizon: int) -> Prediction:
    r"""PILCO's long-term prediction (Deisenroth & Rasmussen 2011): the state itself,
    :math:`x_{t+1} = x_t + f(x_t, u_t)` with f a GP of the full dynamics,
    :math:`\mu_{t+1} = \mu_t + \mu^f`,
    :math:`\Sigma_{t+1} = \Sigma_t + \Sigma^f + \mathrm{cov}(x_t, f) + \mathrm{cov}(f, x_t)`.
    Same moment matching, policy moments and expected cost as :func:`propagate`;
    only the model differs (no approximate model, no nominal trajectory). ``mean``
    and ``cov`` are those of the state x_t, t = 0..N; ``pi`` as in :func:`propagate`."""
    pi = policy.posterior_form(pi)
    d = x0.mean.shape[0]
    weights = second_moment_weights(post)

    def step(carry, _):
        mu, Sigma = carry
        u_mean, u_cov, c_xu = policy.action_moments(pi, mu, Sigma, u_max)
        z_mean = dynamics_gp_input(mu, u_mean)
        z_cov = _state_action_cov(Sigma, c_xu, u_cov)
        y_mean, y_cov, io = gp_moments(post, z_mean, z_cov, weights=weights)
        mu_next, Sigma_next = _add_increment(mu, Sigma, y_mean, y_cov, io[:d, :])
        cost = expected_saturating_cost(mu_next, Sigma_next, goal, width)
        return (mu_next, Sigma_next), (mu_next, Sigma_next, cost, u_mean, jnp.diag(u_cov))

    _, scanned = jax.lax.scan(step, (x0.mean, x0.cov), None, length=horizon)
    c0 = expected_saturating_cost(x0.mean, x0.cov, goal, width)
    return _prediction(x0, c0, scanned)


def expected_return_state(params, post, x0, goal, width, u_max, horizon: int):
    """PILCO's J^pi(theta) = sum_{t=0}^N E[c(x_t)] under :func:`propagate_state`."""
    return jnp.sum(propagate_state(params, post, x0, goal, width, u_max, horizon).cost)
