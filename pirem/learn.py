"""The jit boundaries of Algorithm 1: find pi^a, fit the residual model, improve the policy.

Each phase is one compiled function whose shapes do not depend on how much
data there is (the GP dataset has a fixed, doubling capacity), so a run
compiles each phase once or a few times. Long optimisations run in compiled
chunks with a progress bar between them.
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from pirem import gp, policy, threads
from pirem.config import Config
from pirem.cost import saturating_cost
from pirem.predict import Nominal, expected_return, expected_return_state, propagate_posterior, \
    propagate_state_posterior
from pirem.system import Analytic
from pirem.types import Gaussian, GPData, GPParams, GPPosterior, PolicyParams


class TaskArrays(NamedTuple):
    """What the optimisers need of the task, as arrays (a pytree, traced)."""

    start: jnp.ndarray
    goal: jnp.ndarray
    width: jnp.ndarray
    u_max: jnp.ndarray
    bound: jnp.ndarray | None = None   # (d,) |x| bounds for the pi^a search (inf: none)


# Weight of the pi^a bound penalty per step and coordinate, on the squared excess in units of
# the bound: leaving the bound by 30 % costs about one saturated step of eq. (10).
BOUND_WEIGHT = 10.0

# The cost-width continuation of the pi^a search and of a saturated policy search, by default
WIDTH_SCHEDULE = Config.width_schedule


# --- Algorithm 1, line 1: pi^a on the approximate model -------------------------------

def bound_penalty(xs, bound):
    """sum_t sum_i BOUND_WEIGHT * (max(|x_ti| - b_i, 0) / b_i)^2 (zero where b_i is inf)."""
    excess = jnp.maximum(jnp.abs(xs) - bound[None, :], 0.0) / jnp.where(jnp.isfinite(bound), bound, 1.0)[None, :]
    return BOUND_WEIGHT * jnp.sum(jnp.where(jnp.isfinite(bound)[None, :], excess, 0.0) ** 2)


def _approx_return(params, sim, task, x0s, horizon, noise=None, theta=None):
    """Mean over start states of sum_t c(x_t) on the approximate model (deterministic),
    plus :func:`bound_penalty` where the task bounds the search (``pirem.pia_bounds``).
    ``theta`` (n, p): each start's draw of the model's uncertain coefficients
    (``sim.draw_coefs``; None: the model's own)."""
    return _approx_return_posterior(policy.as_posterior(params), sim, task, x0s, horizon, noise, theta)


def _draw_axes(noise, theta):
    """vmap's in_axes for (x0s, noise, theta), either of the last two possibly None."""
    return 0, None if noise is None else 0, None if theta is None else 0


def _approx_return_posterior(pi, sim, task, x0s, horizon, noise=None, theta=None):
    """:func:`_approx_return` of a policy in its posterior form (``policy.as_posterior``)."""

    def one(x0, w, th):
        xs, _ = sim.closed_loop_posterior(pi, x0, horizon, task.u_max, w, th)
        J = jnp.sum(jax.vmap(saturating_cost, in_axes=(0, None, None))(xs, task.goal, task.width))
        return J if task.bound is None else J + bound_penalty(xs, task.bound)

    return jnp.mean(jax.vmap(one, in_axes=_draw_axes(noise, theta))(x0s, noise, theta))


def _restart_returns(params, sim, task, x0s, horizon, noise=None, theta=None):
    """:func:`_approx_return` of each of R stacked policies: (R,).

    The policies' posterior forms (a 30-point Cholesky each) are computed one at a time
    (``lax.map``), the rollouts for all R at once (``vmap``). A vmapped Cholesky or triangular
    solve is one batched LAPACK call, which jaxlib 0.10 splits over the CPU thread pool and
    waits for; inside a compiled loop that wait can deadlock, every pool thread parked
    (deterministically at R = 64 on the pendulum; 4 times in ~70 discovery runs at R = 16).
    See also :func:`pirem.gp.fit`."""
    return _restart_values(params, lambda pi: _approx_return_posterior(pi, sim, task, x0s, horizon, noise, theta))


def _restart_values(params: PolicyParams, J_of_posterior):
    """``J_of_posterior`` of each of R stacked policies, (R,): the policies' posterior forms one
    at a time (``lax.map``: unbatched 30-point Cholesky factors, see :func:`_restart_returns`),
    the predictions of all R at once (``vmap``)."""
    return jax.vmap(J_of_posterior)(jax.lax.map(policy.as_posterior, params))


class OptState(NamedTuple):
    params: PolicyParams
    opt_state: optax.OptState
    best_params: PolicyParams
    best_value: jnp.ndarray


def _adam(lr):
    return optax.chain(optax.clip_by_global_norm(10.0), optax.adam(lr))


def _update(opt, s: OptState, value, grad) -> OptState:
    """One Adam step of one policy from its loss value and gradient, keeping the best
    parameters seen; a non-finite step restarts from the best parameters so far."""
    finite = jnp.isfinite(value) & jnp.all(jnp.array([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grad)]))
    better = finite & (value < s.best_value)
    best_params = jax.tree.map(lambda a, b: jnp.where(better, a, b), s.params, s.best_params)
    best_value = jnp.where(better, value, s.best_value)
    grad = jax.tree.map(lambda g: jnp.where(finite, g, 0.0), grad)
    updates, opt_state = opt.update(grad, s.opt_state, s.params)
    params = optax.apply_updates(s.params, updates)
    params = jax.tree.map(lambda a, b: jnp.where(finite, a, b), params, s.best_params)
    return OptState(params, opt_state, best_params, best_value)


def _chunk(loss, lr, n_steps, state: OptState, *args):
    """n_steps of Adam on loss(params, *args), keeping the best parameters seen."""
    opt = _adam(lr)

    def step(s: OptState, _):
        value, grad = jax.value_and_grad(loss)(s.params, *args)
        return _update(opt, s, value, grad), value

    return jax.lax.scan(step, state, None, length=n_steps)


def _chunk_restarts(losses, lr, n_steps, states: OptState):
    """n_steps of Adam on each of R stacked policies at once; ``losses(params) -> (R,)``, the
    r-th entry a function of the r-th policy only. Equal, restart for restart, to
    :func:`_chunk` run on each alone (one VJP with unit cotangents gives every restart's own
    gradient; the optimizer steps are vmapped). Returns the states and the values (R, n_steps)."""
    opt = _adam(lr)

    def step(s: OptState, _):
        values, vjp = jax.vjp(losses, s.params)
        (grad,) = vjp(jnp.ones_like(values))
        return jax.vmap(lambda s1, v, g: _update(opt, s1, v, g))(s, values, grad), values

    states, values = jax.lax.scan(step, states, None, length=n_steps)
    return states, values.T


def _run(chunk_fn, state, iters, chunk, desc, progress, *args):
    values = []
    bar = tqdm(total=iters, desc=desc, leave=False, disable=not progress, unit="it")
    done = 0
    while done < iters:
        state, v = chunk_fn(state, *args)
        values.append(np.asarray(v))
        done += chunk
        bar.update(chunk)
        bar.set_postfix(J=f"{float(np.min(state.best_value)):.3f}")
    bar.close()
    return state, np.concatenate(values, axis=-1)


@partial(jax.jit, static_argnames=("sim", "horizon", "n_steps", "lr"))
def _pia_chunk(states, sim, task, x0s, horizon, n_steps, lr, noise=None, theta=None):
    losses = lambda p: _restart_returns(p, sim, task, x0s, horizon, noise, theta)  # noqa: E731
    return _chunk_restarts(losses, lr, n_steps, states)


# Restarts per compiled program of the pi^a search: fixed, so that the result does not depend
# on how many cores run the programs (a different batch size is another program, whose
# rounding differs, and the search amplifies rounding into another local optimum).
RESTARTS_PER_PROGRAM = 4


def _on_cores(fn, stacked, workers: int | None, group: int = RESTARTS_PER_PROGRAM):
    """``fn(stacked)`` for a pytree ``stacked`` whose leaves have the restarts on axis 0: the
    restarts split into contiguous groups of ``group``, the groups run on up to ``workers``
    threads (default one per core; :func:`pirem.threads.map_on_cores`), the outputs' leaves
    concatenated back on axis 0. The restarts are independent, so this is ``fn(stacked)``
    restart for restart to rounding (``tests/test_learn.py``). Per Adam step on this 2-core
    machine, 16 restarts: pendulum 6.2 ms in groups of 4 against 12.1 ms in one program,
    cart-pole 17.7 against 34.1 ms; 8 restarts: 3.0 against 6.6 ms and 10.0 against 19.3 ms."""
    R = jax.tree.leaves(stacked)[0].shape[0]
    if R <= group:
        return fn(stacked)
    parts = threads.map_on_cores(fn, [jax.tree.map(lambda a, i=i: a[i:i + group], stacked)
                                      for i in range(0, R, group)], workers)
    return jax.tree.map(lambda *a: jnp.concatenate(a), *parts)


def _start_draws(k_x0, k_w, task: TaskArrays, n_starts: int, start_std, horizon: int, noise_std=None):
    """``n_starts`` start states N(start, diag(start_std^2)) and, with ``noise_std`` (d,), a
    measurement-noise draw per start and step (None without)."""
    d = task.start.shape[0]
    x0s = task.start[None, :] + start_std * jax.random.normal(k_x0, (n_starts, d))
    if noise_std is None:
        return x0s, None
    return x0s, jnp.asarray(noise_std)[None, None, :] * jax.random.normal(k_w, (n_starts, horizon, d))


def _simulated_draws(sim: Analytic, key, task: TaskArrays, n: int, start_std, horizon: int, noise_std=None):
    """n simulated rollouts' draws from one key: start states and measurement noise
    (:func:`_start_draws`) and the model's uncertain coefficients (``sim.draw_coefs``, None for
    a model without)."""
    x0s, noise = _start_draws(*jax.random.split(key), task, n, start_std, horizon, noise_std)
    return x0s, noise, sim.draw_coefs(jax.random.fold_in(key, 2), n)


def _fresh_states(params, lr) -> OptState:
    """Adam's start for R stacked policies (leading axis R), no best value yet."""
    n = jax.tree.leaves(params)[0].shape[0]
    return OptState(params, jax.vmap(_adam(lr).init)(params), params, jnp.full(n, jnp.inf, dtype=jnp.float64))


def _per_stage(value, n_stages: int, what: str) -> tuple:
    """An int (every stage) or one value per stage of the width schedule, as a tuple."""
    out = tuple(int(v) for v in value) if isinstance(value, (tuple, list)) else (int(value),) * n_stages
    if len(out) != n_stages:
        raise ValueError(f"{what}: {len(out)} values for {n_stages} stages of the width schedule")
    return out


def select_restarts(params, idx):
    """The restarts idx (an index or indices) of stacked policy parameters."""
    return jax.tree.map(lambda a: a[jnp.asarray(idx)], params)


def find_initial_policy(sim: Analytic, task: TaskArrays, horizon: int, key, *, n_basis: int,
                        restarts, iters, lr: float, n_starts: int,
                        start_std, spread, width_schedule=WIDTH_SCHEDULE, chunk: int = 50,
                        progress: bool = True, noise_std=None, workers: int | None = None):
    """pi^a: gradient descent on the approximate model's return from random policies at once
    (vmapped, in groups of :data:`RESTARTS_PER_PROGRAM` on ``workers`` threads, default one
    per core: :func:`_on_cores`), averaged over ``n_starts`` start states drawn from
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
    (:func:`_held_out_returns`).

    Returns the last stage's restarts, stacked and sorted by their best return under the task's
    cost (lowest first), and those returns."""
    n_stages = len(width_schedule)
    rs, its = _per_stage(restarts, n_stages, "restarts"), _per_stage(iters, n_stages, "iters")
    k_init, k_x0 = jax.random.split(key)
    keys = jax.random.split(k_init, rs[0])
    params = jax.vmap(lambda k: policy.init_params(k, task.start, spread, n_basis))(keys)
    x0s, noise = _start_draws(k_x0, jax.random.fold_in(k_x0, 1), task, n_starts, start_std, horizon, noise_std)
    x0s = x0s.at[0].set(task.start)
    theta = sim.draw_coefs(jax.random.fold_in(k_x0, 2), n_starts)
    for i, factor in enumerate(width_schedule):
        if rs[i] < jax.tree.leaves(params)[0].shape[0]:
            held = _held_out_returns(params, sim, task, horizon, jax.random.fold_in(key, i), n_starts, start_std,
                                     noise_std, workers)
            params = select_restarts(params, np.argsort(held, kind="stable")[: rs[i]])
        # The bound (pirem.pia_bounds) joins in the last stage only: the wide stages find a
        # swing-up, the last one pulls it inside the bounds.
        last = i == n_stages - 1
        staged = task._replace(width=task.width * factor, bound=task.bound if last else None)
        n = jax.tree.leaves(params)[0].shape[0]
        states = _fresh_states(params, lr)
        fn = lambda s: _on_cores(lambda g: _pia_chunk(g, sim, staged, x0s, horizon, chunk, lr, noise, theta),  # noqa: E731
                                 s, workers)
        desc = f"pi^a stage {i + 1}/{n_stages} (width x{factor:g}, {n} restarts)"
        states, _ = _run(fn, states, its[i], chunk, desc, progress)
        params = states.best_params
    values = np.asarray(states.best_value)
    order = np.argsort(values, kind="stable")
    return select_restarts(params, order), values[order]


def polish_policy(params: PolicyParams, sim: Analytic, task: TaskArrays, horizon: int, key, *, iters: int,
                  lr: float, n_starts: int, start_std, noise_std=None, chunk: int = 50,
                  progress: bool = True) -> tuple[PolicyParams, float, float]:
    """One policy's return on the approximate model, optimised further from where a search left
    it: ``iters`` Adam steps (rounded up to whole chunks) averaged over ``n_starts`` simulated
    rollouts drawn afresh from ``key`` (start states N(start, diag(start_std^2)), measurement
    noise N(0, diag(noise_std^2)) per step with ``noise_std``, and the model's uncertain
    coefficients, ``sim.draw_coefs``), at ``task``'s width and bound as given.

    A search's restarts each average over a few rollouts (``n_starts`` of
    :func:`find_initial_policy`) and can fit those few; more of them make the return the
    expectation it stands for. Returns the best parameters seen, and the return on these draws
    before and after."""
    one = jax.tree.map(lambda a: a[None], params)
    x0s, noise, theta = _simulated_draws(sim, key, task, n_starts, start_std, horizon, noise_std)
    state = _fresh_states(one, lr)
    state, values = _run(lambda s: _pia_chunk(s, sim, task, x0s, horizon, chunk, lr, noise, theta), state,
                         iters, chunk, f"pi^a polish ({n_starts} simulated rollouts)", progress)
    return (jax.tree.map(lambda a: a[0], state.best_params), float(values[0, 0]),
            float(np.asarray(state.best_value)[0]))


_returns_jit = jax.jit(_restart_returns, static_argnames=("sim", "horizon"))


def _held_out_returns(params, sim, task, horizon, key, n_starts, start_std, noise_std, workers):
    """Each restart's :func:`_approx_return` on ``n_starts`` start states and measurement-noise
    draws that the search did not see (forward only, no gradient): (R,)."""
    k = jax.random.fold_in(key, 0x5E1EC7)
    x0s, noise, theta = _simulated_draws(sim, k, task, n_starts, start_std, horizon, noise_std)
    return np.asarray(_on_cores(lambda p: _returns_jit(p, sim, task, x0s, horizon, noise, theta), params, workers))


@partial(jax.jit, static_argnames=("sim", "horizon"))
def _restart_rollouts(params, sim, task, x0s, horizon, noise=None, theta=None):
    posts = jax.lax.map(policy.as_posterior, params)     # unbatched LAPACK: see _restart_returns
    one = lambda pi, x0, w, th: sim.closed_loop_posterior(pi, x0, horizon, task.u_max, w, th)[0]  # noqa: E731
    over_draws = jax.vmap(one, in_axes=(None,) + _draw_axes(noise, theta))
    return jax.vmap(lambda pi: over_draws(pi, x0s, noise, theta))(posts)


def held_out_rollouts(params, sim, task, horizon, key, n_draws, start_std, noise_std=None,
                      workers: int | None = None) -> np.ndarray:
    """The closed-loop trajectories of each of R stacked policies on the approximate model from
    ``n_draws`` start states N(start, diag(start_std^2)), each seen through a measurement-noise
    draw N(0, diag(noise_std^2)) per step (none without ``noise_std``), as the real rollouts
    are: states (R, n_draws, N+1, d), for a success rate per policy. The draws depend on
    ``key`` only, so every policy is judged on the same ones."""
    x0s, noise, theta = _simulated_draws(sim, key, task, n_draws, start_std, horizon, noise_std)
    return np.asarray(_on_cores(lambda p: _restart_rollouts(p, sim, task, x0s, horizon, noise, theta), params,
                                workers))


# --- Algorithm 1, line 6: the residual GP ----------------------------------------------

def fit_model(data: GPData, steps: int) -> tuple[GPPosterior, GPParams, np.ndarray]:
    """Evidence maximisation (eq. 8) for each output (on both cores: gp.fit_parallel), then
    the posterior."""
    params, nle = gp.fit_parallel(data, steps=steps)
    return gp.posterior(data, params), params, np.asarray(nle)


# --- Algorithm 1, lines 7-10: policy improvement ----------------------------------------

@partial(jax.jit, static_argnames=("n_steps", "lr"))
def _pirem_chunk(state, post, nominal, dx0, task, n_steps, lr):
    loss = lambda p: expected_return(p, post, nominal, dx0, task.goal, task.width, task.u_max)  # noqa: E731
    return _chunk(loss, lr, n_steps, state)


def _improve(chunk_fn, params, task: TaskArrays, n_terms: int, iters: int, lr: float, chunk: int,
             desc: str, progress: bool, saturated_schedule=WIDTH_SCHEDULE, stacked: bool = False):
    """Adam on a model's expected return, keeping the best parameters.

    When the first chunk finds the expected return saturated (every one of the
    ``n_terms`` expected costs within 0.5 % of 1, so its gradient vanishes, as
    for a random policy far from the goal), the optimisation restarts with the
    cost width annealed through ``saturated_schedule`` times sigma_c, ``iters``
    steps per stage, as in the search for pi^a. The rule is the same for every
    method; a policy that already nears the goal (pi^a) never triggers it.

    ``stacked``: ``params`` holds R starting points on axis 0 and ``chunk_fn`` is a restarts
    chunk (:func:`_chunk_restarts`), run in groups of :data:`RESTARTS_PER_PROGRAM` on one
    thread per core (:func:`_on_cores`; ``benchmarks/improve_restarts.py``: 8 restarts cost
    2.9-3.8 times one start this way, 4.8-7.0 times as one program). Each restart has its own
    Adam state and best parameters; the width schedule runs only when every restart starts
    saturated (one that is not makes the search live at the task's width); the restart with the
    lowest best expected return is kept, with its J history."""
    if stacked:
        fresh = lambda p: _fresh_states(p, lr)  # noqa: E731
        step = lambda s, t: _on_cores(lambda st: chunk_fn(st, t), s, None)  # noqa: E731
    else:
        fresh = lambda p: OptState(p, _adam(lr).init(p), p, jnp.array(jnp.inf, dtype=jnp.float64))  # noqa: E731
        step = chunk_fn

    def kept(state, p, values):
        if not stacked:
            return p, values
        best = int(np.argmin(np.asarray(state.best_value)))
        return select_restarts(p, best), values[best]

    fn = lambda s, t=task: step(s, t)  # noqa: E731
    state, values = _run(fn, fresh(params), chunk, chunk, desc, progress)
    if np.any(values[..., 0] < 0.995 * n_terms):
        if iters > chunk:
            state, more = _run(fn, state, iters - chunk, chunk, desc, progress)
            values = np.concatenate([values, more], axis=-1)
        return kept(state, state.best_params, values)
    p = params
    history = [values]
    for factor in saturated_schedule:
        staged = task._replace(width=task.width * factor)
        state, v = _run(lambda s, t=staged: step(s, t), fresh(p), iters, chunk,
                        f"{desc} (saturated: width x{factor:g})", progress)
        p = state.best_params
        history.append(v)
    return kept(state, p, np.concatenate(history, axis=-1))


def improve_policy(params: PolicyParams, post: GPPosterior, nominal: Nominal, dx0: Gaussian,
                   task: TaskArrays, *, iters: int, lr: float, chunk: int = 50, progress: bool = True,
                   saturated_schedule=WIDTH_SCHEDULE, restarts: int = 1, key=None, restart_spread: float = 0.1):
    """Gradient-based minimisation of the PI-REM expected return (eqs. 11-12).
    Returns the best parameters and the J history. ``restarts`` > 1: from
    :func:`restart_starts` (``params`` itself and ``restarts`` - 1 perturbations of it, drawn
    from ``key``), optimised together (vmapped, in groups on the cores: :func:`_improve`, ``stacked``);
    the J history is then the kept restart's."""
    if restarts > 1:
        params = restart_starts(params, key, restarts, restart_spread)
        fn = lambda s, t: _pirem_restarts_chunk(s, post, nominal, dx0, t, chunk, lr)  # noqa: E731
    else:
        fn = lambda s, t: _pirem_chunk(s, post, nominal, dx0, t, chunk, lr)  # noqa: E731
    return _improve(fn, params, task, nominal.xa.shape[0], iters, lr, chunk, "policy (PI-REM)", progress,
                    saturated_schedule, stacked=restarts > 1)


@partial(jax.jit, static_argnames=("horizon", "n_steps", "lr"))
def _pilco_chunk(state, post, x0, task, horizon, n_steps, lr):
    loss = lambda p: expected_return_state(p, post, x0, task.goal, task.width, task.u_max, horizon)  # noqa: E731
    return _chunk(loss, lr, n_steps, state)


def improve_policy_pilco(params: PolicyParams, post: GPPosterior, x0: Gaussian, task: TaskArrays,
                         horizon: int, *, iters: int, lr: float, chunk: int = 50,
                         progress: bool = True, saturated_schedule=WIDTH_SCHEDULE, restarts: int = 1,
                         key=None, restart_spread: float = 0.1):
    """The PILCO baseline's policy improvement: the same optimizer, chunks, best-keeping,
    saturation rule and restarts as :func:`improve_policy`, on the full-dynamics GP's
    expected return."""
    if restarts > 1:
        params = restart_starts(params, key, restarts, restart_spread)
        fn = lambda s, t: _pilco_restarts_chunk(s, post, x0, t, horizon, chunk, lr)  # noqa: E731
    else:
        fn = lambda s, t: _pilco_chunk(s, post, x0, t, horizon, chunk, lr)  # noqa: E731
    return _improve(fn, params, task, horizon + 1, iters, lr, chunk, "policy (PILCO)", progress,
                    saturated_schedule, stacked=restarts > 1)


# --- lines 7-10 from several starting points at once --------------------------------------

def restart_starts(params: PolicyParams, key, k: int, spread: float) -> PolicyParams:
    """k starting points of a policy improvement, stacked on axis 0: ``params`` itself first,
    then k - 1 perturbations of it, each RBF center moved by ``spread`` times the policy's
    lengthscale and each pseudo-target by ``spread`` (in the pre-squash units of eq. 9, where
    the squashing spans its range over about pi/2), independent N(0, 1) draws from ``key``;
    the lengthscales are kept."""
    if key is None:
        raise ValueError("restart_starts: restarts > 1 need a PRNG key")
    kc, kt = jax.random.split(key)
    ls = jnp.exp(params.log_lengthscale)
    moved = PolicyParams(
        params.centers[None] + spread * ls[None, None, :] * jax.random.normal(kc, (k - 1,) + params.centers.shape),
        jnp.broadcast_to(params.log_lengthscale, (k - 1,) + params.log_lengthscale.shape),
        params.targets[None] + spread * jax.random.normal(kt, (k - 1,) + params.targets.shape))
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), params, moved)


@partial(jax.jit, static_argnames=("n_steps", "lr"))
def _pirem_restarts_chunk(states, post, nominal, dx0, task, n_steps, lr):
    J = lambda pi: jnp.sum(propagate_posterior(pi, post, nominal, dx0, task.goal, task.width,  # noqa: E731
                                               task.u_max).cost)
    return _chunk_restarts(lambda p: _restart_values(p, J), lr, n_steps, states)


@partial(jax.jit, static_argnames=("horizon", "n_steps", "lr"))
def _pilco_restarts_chunk(states, post, x0, task, horizon, n_steps, lr):
    J = lambda pi: jnp.sum(propagate_state_posterior(pi, post, x0, task.goal, task.width,  # noqa: E731
                                                     task.u_max, horizon).cost)
    return _chunk_restarts(lambda p: _restart_values(p, J), lr, n_steps, states)
