"""Algorithm 1, line 1, at its jit boundaries: the return of policies on a differentiable
approximate model (deterministic rollouts, eq. 1's cost summed), the search for pi^a from
random policies at once, the polish of one policy, and the closed-loop rollouts a success rate
is read from. The strategy around them (restarts, batches, success rates) is
:mod:`pirem.search`.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from pirem import draws, policy, profile
from pirem.arrays import device
from pirem.config import WIDTH_SCHEDULE
from pirem.cost import saturating_cost
from pirem.optim import (
    adam_chunk_restarts,
    fresh_states,
    on_cores,
    per_stage,
    restart_values,
    run_chunks,
    select_restarts,
)
from pirem.system import Analytic
from pirem.types import PolicyParams, TaskArrays

# Weight of the pi^a bound penalty per step and coordinate, on the squared excess in units of
# the bound: leaving the bound by 30 % costs about one saturated step of eq. (10).
BOUND_WEIGHT = 10.0


def bound_penalty(xs, bound):
    """sum_t sum_i BOUND_WEIGHT * (max(|x_ti| - b_i, 0) / b_i)^2 (zero where b_i is inf)."""
    excess = jnp.maximum(jnp.abs(xs) - bound[None, :], 0.0) / jnp.where(jnp.isfinite(bound), bound, 1.0)[None, :]
    return BOUND_WEIGHT * jnp.sum(jnp.where(jnp.isfinite(bound)[None, :], excess, 0.0) ** 2)


def draw_axes(noise, theta):
    """vmap's in_axes for (x0s, noise, theta), either of the last two possibly None."""
    return 0, None if noise is None else 0, None if theta is None else 0


def approx_return(pi, sim, task, x0s, horizon, noise=None, theta=None):
    """Mean over start states of sum_t c(x_t) on the approximate model (deterministic) under
    the policy ``pi`` (its parameters or its posterior form: :func:`pirem.policy.posterior_form`),
    plus :func:`bound_penalty` where the task bounds the search (``pirem.pia_bounds``).
    ``theta`` (n, p): each start's draw of the model's uncertain coefficients
    (``sim.draw_coefs``; None: the model's own)."""
    pi = policy.posterior_form(pi)

    def one(x0, w, th):
        xs, _ = sim.closed_loop_posterior(pi, x0, horizon, task.u_max, w, th)
        J = jnp.sum(jax.vmap(saturating_cost, in_axes=(0, None, None))(xs, task.goal, task.width))
        return J if task.bound is None else J + bound_penalty(xs, task.bound)

    return jnp.mean(jax.vmap(one, in_axes=draw_axes(noise, theta))(x0s, noise, theta))


def restart_returns(params, sim, task, x0s, horizon, noise=None, theta=None):
    """:func:`approx_return` of each of R stacked policies: (R,).

    The policies' posterior forms (a 30-point Cholesky each) are computed one at a time
    (``lax.map``), the rollouts for all R at once (``vmap``). A vmapped Cholesky or triangular
    solve is one batched LAPACK call, which jaxlib 0.10 splits over the CPU thread pool and
    waits for; inside a compiled loop that wait can deadlock, every pool thread parked
    (deterministically at R = 64 on the pendulum; 4 times in ~70 discovery runs at R = 16).
    See also :func:`pirem.gp.fit`."""
    return restart_values(params, lambda pi: approx_return(pi, sim, task, x0s, horizon, noise, theta))


@partial(jax.jit, static_argnames=("sim", "horizon", "n_steps", "lr"))
def pia_chunk(states, sim, task, x0s, horizon, n_steps, lr, noise=None, theta=None):
    losses = lambda p: restart_returns(p, sim, task, x0s, horizon, noise, theta)  # noqa: E731
    return adam_chunk_restarts(losses, lr, n_steps, states)


def start_draws(key, task: TaskArrays, n_starts: int, start_std, horizon: int, noise_std=None):
    """``n_starts`` start states N(start, diag(start_std^2)) and, with ``noise_std`` (d,), a
    measurement-noise draw per start and step (None without), drawn on the host from ``key``
    (:mod:`pirem.draws`)."""
    rng = draws.generator(key)
    start = np.asarray(task.start, dtype=np.float64)
    x0s = device(start + np.asarray(start_std) * rng.standard_normal((n_starts, start.shape[0])))
    if noise_std is None:
        return x0s, None
    return x0s, device(np.asarray(noise_std) * rng.standard_normal((n_starts, horizon, start.shape[0])))


def simulated_draws(sim: Analytic, key, task: TaskArrays, n: int, start_std, horizon: int, noise_std=None):
    """n simulated rollouts' draws from one key: start states and measurement noise
    (:func:`start_draws`) and the model's uncertain coefficients (``sim.draw_coefs``, None for
    a model without)."""
    x0s, noise = start_draws(key, task, n, start_std, horizon, noise_std)
    return x0s, noise, sim.draw_coefs(jax.random.fold_in(key, 2), n)


def find_initial_policy(sim: Analytic, task: TaskArrays, horizon: int, key, *, n_basis: int,
                        restarts, iters, lr: float, n_starts: int,
                        start_std, spread, width_schedule=WIDTH_SCHEDULE, chunk: int = 50,
                        progress: bool = True, noise_std=None, workers: int | None = None,
                        init: PolicyParams | None = None, coef_scale: float = 1.0):
    """pi^a: gradient descent on the approximate model's return from random policies at once
    (vmapped, in groups of :data:`RESTARTS_PER_PROGRAM` on ``workers`` threads, default one
    per core: :func:`on_cores`), averaged over ``n_starts`` start states drawn from
    N(start, diag(start_std^2)); with ``noise_std`` (d,), the policy sees each start's states
    through a fixed draw of measurement noise N(0, diag(noise_std^2)) per step, as on the real
    system.

    The cost width is annealed (continuation): the first stage uses ``width_schedule[0]``
    times sigma_c, whose gradient reaches a random policy far from the goal, then each narrower
    stage starts where the last one ended, ending at the task's own sigma_c. ``restarts`` and
    ``iters`` (Adam steps) are one int for every stage or one per stage. Where the restarts
    shrink from one stage to the next (successive halving: many cheap starts, the promising
    ones optimised further), the ones that go on are those with the lowest return at the task's
    own width on start states and noise draws the search does not see
    (:func:`held_out_returns`).

    ``init``: k <= restarts[0] stacked policies that take the place of the first k random
    ones (a re-plan's warm start: the policy so far and perturbations of it).

    ``coef_scale``: the simulated rollouts' draws of the model's uncertain coefficients
    (``sim.draw_coefs``, ``sim.scaled_coefs``) times this, on a model that has them: every force effect's
    coefficients are zero for no effect, so at 0 the model is the one before its effects were
    added, at 1 the corrected one (a re-plan's continuation: :func:`pirem.warm.continuation`).

    Returns the last stage's restarts, stacked and sorted by their best return under the task's
    cost (lowest first), and those returns."""
    n_stages = len(width_schedule)
    rs, its = per_stage(restarts, n_stages, "restarts"), per_stage(iters, n_stages, "iters")
    k_init, k_x0 = jax.random.fold_in(key, 0), jax.random.fold_in(key, 1)
    params = policy.init_params(k_init, task.start, spread, n_basis, int(np.size(task.u_max)), n=rs[0])
    if init is not None:
        params = jax.tree.map(lambda a, b: device(np.concatenate([b, np.asarray(a)[b.shape[0]:]])), params, init)
    x0s, noise = start_draws(k_x0, task, n_starts, start_std, horizon, noise_std)
    x0s = device(np.concatenate([np.asarray(task.start)[None], np.asarray(x0s)[1:]]))
    theta = sim.draw_coefs(jax.random.fold_in(k_x0, 2), n_starts)
    theta = theta if theta is None or coef_scale == 1.0 else sim.scaled_coefs(theta, coef_scale)
    for i, factor in enumerate(width_schedule):
        if rs[i] < jax.tree.leaves(params)[0].shape[0]:
            with profile.phase("successive halving"):
                held = held_out_returns(params, sim, task, horizon, jax.random.fold_in(key, i), n_starts,
                                        start_std, noise_std, workers)
            params = select_restarts(params, np.argsort(held, kind="stable")[: rs[i]])
        # The bound (pirem.pia_bounds) joins in the last stage only: the wide stages find a
        # swing-up, the last one pulls it inside the bounds.
        last = i == n_stages - 1
        staged = task._replace(width=task.width * factor, bound=task.bound if last else None)
        n = jax.tree.leaves(params)[0].shape[0]
        states = fresh_states(params, lr)
        fn = lambda s: on_cores(lambda g: pia_chunk(g, sim, staged, x0s, horizon, chunk, lr, noise, theta),  # noqa: E731
                                 s, workers)
        desc = f"pi^a stage {i + 1}/{n_stages} (width x{factor:g}, {n} restarts)"
        with profile.phase(f"stage {i + 1}"):
            states, _ = run_chunks(fn, states, its[i], chunk, desc, progress)
        params = states.best_params
    values = np.asarray(states.best_value)
    order = np.argsort(values, kind="stable")
    return select_restarts(params, order), values[order]


def refine_policies(params: PolicyParams, sim: Analytic, task: TaskArrays, horizon: int, key, *, iters: int,
                    lr: float, n_starts: int, start_std, noise_std=None, chunk: int = 50, progress: bool = True,
                    desc: str = "pi^a refine", workers: int | None = None):
    """R stacked policies' return on the approximate model, optimised further from where they
    are: ``iters`` Adam steps (rounded up to whole chunks) averaged over ``n_starts`` simulated
    rollouts drawn afresh from ``key`` (start states N(start, diag(start_std^2)), measurement
    noise N(0, diag(noise_std^2)) per step with ``noise_std``, and the model's uncertain
    coefficients, ``sim.draw_coefs``), at ``task``'s width and bound as given, the restarts in
    groups on the cores (:func:`on_cores`). Returns the best parameters each reached (stacked),
    and each one's return on these draws before and after: (R,), (R,)."""
    x0s, noise, theta = simulated_draws(sim, key, task, n_starts, start_std, horizon, noise_std)
    state = fresh_states(params, lr)
    fn = lambda s: on_cores(lambda g: pia_chunk(g, sim, task, x0s, horizon, chunk, lr, noise, theta),  # noqa: E731
                             s, workers)
    state, values = run_chunks(fn, state, iters, chunk, f"{desc} ({n_starts} simulated rollouts)", progress)
    return state.best_params, np.asarray(values[:, 0]), np.asarray(state.best_value)


def polish_policy(params: PolicyParams, sim: Analytic, task: TaskArrays, horizon: int, key, *, iters: int,
                  lr: float, n_starts: int, start_std, noise_std=None, chunk: int = 50,
                  progress: bool = True) -> tuple[PolicyParams, float, float]:
    """One policy optimised further (:func:`refine_policies`). A search's restarts each average
    over a few rollouts (``n_starts`` of :func:`find_initial_policy`) and can fit those few;
    more of them make the return the expectation it stands for. Returns the best parameters
    seen, and the return on these draws before and after."""
    one = jax.tree.map(lambda a: a[None], params)
    best, before, after = refine_policies(one, sim, task, horizon, key, iters=iters, lr=lr, n_starts=n_starts,
                                          start_std=start_std, noise_std=noise_std, chunk=chunk, progress=progress,
                                          desc="pi^a polish")
    return jax.tree.map(lambda a: a[0], best), float(before[0]), float(after[0])


_returns_jit = jax.jit(restart_returns, static_argnames=("sim", "horizon"))


def held_out_returns(params, sim, task, horizon, key, n_starts, start_std, noise_std, workers):
    """Each restart's :func:`approx_return` on ``n_starts`` start states and measurement-noise
    draws that the search did not see (forward only, no gradient): (R,)."""
    k = jax.random.fold_in(key, 0x5E1EC7)
    x0s, noise, theta = simulated_draws(sim, k, task, n_starts, start_std, horizon, noise_std)
    return np.asarray(on_cores(lambda p: _returns_jit(p, sim, task, x0s, horizon, noise, theta), params, workers))


@partial(jax.jit, static_argnames=("sim", "horizon"))
def restart_rollouts(params, sim, task, x0s, horizon, noise=None, theta=None):
    posts = jax.lax.map(policy.as_posterior, params)     # unbatched LAPACK: see restart_returns
    one = lambda pi, x0, w, th: sim.closed_loop_posterior(pi, x0, horizon, task.u_max, w, th)[0]  # noqa: E731
    over_draws = jax.vmap(one, in_axes=(None,) + draw_axes(noise, theta))
    return jax.vmap(lambda pi: over_draws(pi, x0s, noise, theta))(posts)


def held_out_rollouts(params, sim, task, horizon, key, n_draws, start_std, noise_std=None,
                      workers: int | None = None) -> np.ndarray:
    """The closed-loop trajectories of each of R stacked policies on the approximate model from
    ``n_draws`` start states N(start, diag(start_std^2)), each seen through a measurement-noise
    draw N(0, diag(noise_std^2)) per step (none without ``noise_std``), as the real rollouts
    are: states (R, n_draws, N+1, d), for a success rate per policy. The draws depend on
    ``key`` only, so every policy is judged on the same ones."""
    x0s, noise, theta = simulated_draws(sim, key, task, n_draws, start_std, horizon, noise_std)
    return np.asarray(on_cores(lambda p: restart_rollouts(p, sim, task, x0s, horizon, noise, theta), params,
                                workers))

