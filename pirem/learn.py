"""The jit boundaries of Algorithm 1's learning: fit the residual model (line 6) and improve the
policy on it (lines 7-10), for PI-REM and for the PILCO baselines.

Each phase is one compiled function whose shapes do not depend on how much data there is (the
GP dataset has a fixed, doubling capacity), so a run compiles each phase once or a few times.
Long optimisations run in compiled chunks with a progress bar between them
(:mod:`pirem.optim`). Line 1's search for pi^a is :mod:`pirem.pia_opt` and :mod:`pirem.search`.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from pirem import gp
from pirem.config import WIDTH_SCHEDULE
from pirem.optim import (
    OptState,
    adam,
    adam_chunk,
    adam_chunk_restarts,
    fresh_states,
    on_cores,
    restart_values,
    run_chunks,
    select_restarts,
)
from pirem.predict import (
    Nominal,
    expected_return,
    expected_return_state,
    propagate_posterior,
    propagate_state_posterior,
)
from pirem.types import Gaussian, GPData, GPParams, GPPosterior, PolicyParams, TaskArrays

__all__ = ["TaskArrays", "fit_model", "improve_policy", "improve_policy_pilco", "restart_starts"]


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
    return adam_chunk(loss, lr, n_steps, state)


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
    chunk (:func:`adam_chunk_restarts`), run in groups of :data:`RESTARTS_PER_PROGRAM` on one
    thread per core (:func:`on_cores`; ``benchmarks/improve_restarts.py``: 8 restarts cost
    2.9-3.8 times one start this way, 4.8-7.0 times as one program). Each restart has its own
    Adam state and best parameters; the width schedule runs only when every restart starts
    saturated (one that is not makes the search live at the task's width); the restart with the
    lowest best expected return is kept, with its J history."""
    if stacked:
        fresh = lambda p: fresh_states(p, lr)  # noqa: E731
        step = lambda s, t: on_cores(lambda st: chunk_fn(st, t), s, None)  # noqa: E731
    else:
        fresh = lambda p: OptState(p, adam(lr).init(p), p, jnp.array(jnp.inf, dtype=jnp.float64))  # noqa: E731
        step = chunk_fn

    def kept(state, p, values):
        if not stacked:
            return p, values
        best = int(np.argmin(np.asarray(state.best_value)))
        return select_restarts(p, best), values[best]

    fn = lambda s, t=task: step(s, t)  # noqa: E731
    state, values = run_chunks(fn, fresh(params), chunk, chunk, desc, progress)
    if np.any(values[..., 0] < 0.995 * n_terms):
        if iters > chunk:
            state, more = run_chunks(fn, state, iters - chunk, chunk, desc, progress)
            values = np.concatenate([values, more], axis=-1)
        return kept(state, state.best_params, values)
    p = params
    history = [values]
    for factor in saturated_schedule:
        staged = task._replace(width=task.width * factor)
        state, v = run_chunks(lambda s, t=staged: step(s, t), fresh(p), iters, chunk,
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
    return adam_chunk(loss, lr, n_steps, state)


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
    return adam_chunk_restarts(lambda p: restart_values(p, J), lr, n_steps, states)


@partial(jax.jit, static_argnames=("horizon", "n_steps", "lr"))
def _pilco_restarts_chunk(states, post, x0, task, horizon, n_steps, lr):
    J = lambda pi: jnp.sum(propagate_state_posterior(pi, post, x0, task.goal, task.width,  # noqa: E731
                                                     task.u_max, horizon).cost)
    return adam_chunk_restarts(lambda p: restart_values(p, J), lr, n_steps, states)

