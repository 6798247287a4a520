"""The optimizer every policy search shares: Adam steps compiled in chunks (``lax.scan``),
the best parameters kept, one policy or R stacked restarts at once, and the restarts run in
groups on the cores.

Each chunk is one compiled program whose shapes do not depend on the data; a Python loop
runs the chunks with a progress bar between them (:func:`run_chunks`).
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from pirem import policy, threads
from pirem.arrays import device
from pirem.types import PolicyParams


class OptState(NamedTuple):
    params: PolicyParams
    opt_state: optax.OptState
    best_params: PolicyParams
    best_value: jnp.ndarray


def adam(lr):
    return optax.chain(optax.clip_by_global_norm(10.0), optax.adam(lr))


def adam_update(opt, s: OptState, value, grad) -> OptState:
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


def adam_chunk(loss, lr, n_steps, state: OptState, *args):
    """n_steps of Adam on loss(params, *args), keeping the best parameters seen."""
    opt = adam(lr)

    def step(s: OptState, _):
        value, grad = jax.value_and_grad(loss)(s.params, *args)
        return adam_update(opt, s, value, grad), value

    return jax.lax.scan(step, state, None, length=n_steps)


def adam_chunk_restarts(losses, lr, n_steps, states: OptState):
    """n_steps of Adam on each of R stacked policies at once; ``losses(params) -> (R,)``, the
    r-th entry a function of the r-th policy only. Equal, restart for restart, to
    :func:`adam_chunk` run on each alone (one VJP with unit cotangents gives every restart's own
    gradient; the optimizer steps are vmapped). Returns the states and the values (R, n_steps)."""
    opt = adam(lr)

    def step(s: OptState, _):
        values, vjp = jax.vjp(losses, s.params)
        (grad,) = vjp(jnp.ones_like(values))
        return jax.vmap(lambda s1, v, g: adam_update(opt, s1, v, g))(s, values, grad), values

    states, values = jax.lax.scan(step, states, None, length=n_steps)
    return states, values.T


def run_chunks(chunk_fn, state, iters, chunk, desc, progress, *args):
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


@partial(jax.jit, static_argnums=1)
def fresh_states(params, lr) -> OptState:
    """Adam's start for R stacked policies (leading axis R), no best value yet (one compiled
    program, not one eager operation per leaf)."""
    n = jax.tree.leaves(params)[0].shape[0]
    return OptState(params, jax.vmap(adam(lr).init)(params), params, jnp.full(n, jnp.inf, dtype=jnp.float64))


def per_stage(value, n_stages: int, what: str) -> tuple:
    """An int (every stage) or one value per stage of the width schedule, as a tuple."""
    out = tuple(int(v) for v in value) if isinstance(value, (tuple, list)) else (int(value),) * n_stages
    if len(out) != n_stages:
        raise ValueError(f"{what}: {len(out)} values for {n_stages} stages of the width schedule")
    return out


def select_restarts(params, idx):
    """The restarts idx (an index or indices) of stacked policy parameters."""
    return jax.tree.map(lambda a: device(np.asarray(a)[np.asarray(idx)]), params)


# Restarts per compiled program of the pi^a search: fixed, so that the result does not depend
# on how many cores run the programs (a different batch size is another program, whose
# rounding differs, and the search amplifies rounding into another local optimum).
RESTARTS_PER_PROGRAM = 4


def on_cores(fn, stacked, workers: int | None, group: int = RESTARTS_PER_PROGRAM):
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
    # split and joined on the host: eager slices and concatenations would each be a compiled program
    host = jax.tree.map(np.asarray, stacked)
    parts = threads.map_on_cores(fn, [jax.tree.map(lambda a, i=i: a[i:i + group], host)
                                      for i in range(0, R, group)], workers)
    return jax.tree.map(lambda *a: device(np.concatenate([np.asarray(x) for x in a])), *parts)


def restart_values(params: PolicyParams, J_of_posterior):
    """``J_of_posterior`` of each of R stacked policies, (R,): the policies' posterior forms one
    at a time (``lax.map``: unbatched 30-point Cholesky factors, see :func:`pirem.pia_opt.restart_returns`),
    the predictions of all R at once (``vmap``)."""
    return jax.vmap(J_of_posterior)(jax.lax.map(policy.as_posterior, params))

