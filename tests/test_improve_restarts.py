"""The policy improvement from k starting points at once (``Config.improve_restarts``): the
vmapped program equals each start optimised alone by the single-start program, and the kept
restart is the one with the lowest expected return (issue 21, item 4)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from support.problems import small_pirem_problem as _problem

from pirem import config, gp, learn, optim, policy
from pirem.errors import UserError
from pirem.predict import expected_return, expected_return_state
from pirem.types import Gaussian

R, LR = 5, 0.01    # 5 restarts: a group of optim.RESTARTS_PER_PROGRAM = 4 and one of 1


def _pirem_problem(live: bool):
    """A small PI-REM problem; ``live``: the goal at the nominal trajectory, so the expected
    return is not saturated and the search runs at the task's width (else the width schedule)."""
    X, Y, nominal, task, params, start = _problem(seed=0, n=60)
    if live:
        task = task._replace(goal=jnp.zeros(2), width=jnp.asarray(1.0))
    post, _, _ = learn.fit_model(gp.make_data(X, Y, 64), 5)
    return post, nominal, task, params, start


# The whole improvement (20 or more Adam steps) from the batched program against each start run
# alone: the same arithmetic up to the order of its reductions, which the CPU's vector width
# decides; on one 2-core machine the two differed by 1.3e-10 in a policy weight of 0.099 after
# 20 steps (within 1e-10 on another). The starts are perturbations of 0.1: a wrong kept one is far off.
WHOLE_RUN_TOL = 1e-8


def _close(a, b, tol):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=tol, atol=tol)


def test_restart_starts_are_the_policy_and_seeded_perturbations_of_it():
    *_, params, _ = _problem(seed=0, n=60)
    s = policy.perturbed(params, jax.random.PRNGKey(7), 4, 0.1)
    assert s.centers.shape == (4,) + params.centers.shape
    _close(optim.select_restarts(s, 0), params, 0.0)
    np.testing.assert_array_equal(np.asarray(s.log_lengthscale), np.broadcast_to(params.log_lengthscale, (4, 2)))
    moved = np.asarray(s.targets[1:] - params.targets[None])
    assert np.all(np.abs(moved) > 0) and 0.05 < moved.std() < 0.2
    _close(s, policy.perturbed(params, jax.random.PRNGKey(7), 4, 0.1), 0.0)
    with pytest.raises(ValueError, match="PRNG key"):
        policy.perturbed(params, None, 4, 0.1)


@pytest.mark.slow
def test_the_restarts_chunk_equals_each_start_alone(steps=10):
    """One compiled chunk of Adam steps, the restarts in groups on the cores' threads as
    improve_policy runs them: every restart's values, parameters and Adam state equal the
    single-start chunk's on that start, to 1e-10 (10 steps: the chunk the tests below compile,
    so they reuse it)."""
    post, nominal, task, params, start = _pirem_problem(live=True)
    starts = policy.perturbed(params, jax.random.PRNGKey(1), R, 0.1)
    chunk = lambda s: learn._improve_restarts_chunk(s, learn.Residual(post, nominal, start), task, steps, LR)  # noqa: E731
    together, values = optim.on_cores(chunk, optim.fresh_states(starts, LR), workers=2)
    assert values.shape == (R, steps)
    for r in range(R):
        p_r = optim.select_restarts(starts, r)
        alone, v_r = learn._improve_chunk(optim.OptState(p_r, optim.adam(LR).init(p_r), p_r, jnp.asarray(jnp.inf)),
                                          learn.Residual(post, nominal, start), task, steps, LR)
        np.testing.assert_allclose(values[r], v_r, rtol=1e-10, atol=1e-10)
        _close(alone, jax.tree.map(lambda a, r=r: a[r], together), 1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("live", [True, False], ids=["at-the-task-width", "saturated-width-schedule"])
def test_improve_policy_with_restarts_keeps_the_best_start_optimised_alone(live):
    """The whole improvement (chunks, best-keeping, the saturation rule) from R starts: the kept
    policy is, to WHOLE_RUN_TOL, what the single-start improvement gives on the start whose result has
    the lowest expected return at the task's width (each start run alone)."""
    post, nominal, task, params, start = _pirem_problem(live)
    key = jax.random.PRNGKey(1)
    kw = dict(iters=20, lr=LR, chunk=10, progress=False, saturated_schedule=(2.0, 1.0))
    kept, hist = learn.improve_policy(params, post, nominal, start, task, restarts=R, key=key, **kw)
    starts = policy.perturbed(params, key, R, 0.1)
    J_jit = jax.jit(lambda p: expected_return(p, post, nominal, start, task.goal, task.width, task.u_max))
    J = lambda p: float(J_jit(p))  # noqa: E731
    alone = [learn.improve_policy(optim.select_restarts(starts, r), post, nominal, start, task, **kw)
             for r in range(R)]
    returns = [J(p) for p, _ in alone]
    best = int(np.argmin(returns))
    _close(kept, alone[best][0], WHOLE_RUN_TOL)
    np.testing.assert_allclose(hist, alone[best][1], rtol=WHOLE_RUN_TOL, atol=WHOLE_RUN_TOL)
    assert len(hist) == (20 if live else 10 + 2 * 20)     # saturated: the first chunk, then 2 stages
    assert J(kept) <= min(returns) + 1e-10
    assert len(set(np.round(returns, 12))) == R      # the starts did differ


@pytest.mark.slow
def test_pilco_improvement_with_restarts_keeps_the_best_start_optimised_alone():
    X, Y, _, task, params, start = _problem(seed=2, n=60, H=10)
    d = 2
    X = X[:, :d + 1]                                   # PILCO's input (x, u), target x_{t+1} - x_t
    post, _, _ = learn.fit_model(gp.make_data(X, Y, 64), 5)
    task = task._replace(goal=jnp.zeros(d), width=jnp.asarray(1.0))
    x0 = Gaussian(jnp.zeros(d), 0.01 * jnp.eye(d))
    key = jax.random.PRNGKey(3)
    kw = dict(iters=20, lr=LR, chunk=10, progress=False)
    k = 2                                              # one program (the grouping is tested above)
    kept, _ = learn.improve_policy_pilco(params, post, x0, task, 10, restarts=k, key=key, **kw)
    starts = policy.perturbed(params, key, k, 0.1)
    alone = [learn.improve_policy_pilco(optim.select_restarts(starts, r), post, x0, task, 10, **kw)[0]
             for r in range(k)]
    J = jax.jit(lambda p: expected_return_state(p, post, x0, task.goal, task.width, task.u_max, 10))
    returns = [float(J(p)) for p in alone]
    _close(kept, alone[int(np.argmin(returns))], WHOLE_RUN_TOL)


def test_the_restarts_program_holds_no_batched_policy_cholesky():
    """The policies' 30-point (here 10-point) Cholesky factors are formed one restart at a time
    (lax.map), never as one LAPACK call batched over the restarts."""
    post, nominal, task, params, start = _pirem_problem(live=True)
    k = 5
    states = optim.fresh_states(policy.perturbed(params, jax.random.PRNGKey(1), k, 0.1), LR)
    text = learn._improve_restarts_chunk.lower(states, learn.Residual(post, nominal, start), task, 2, LR).as_text()
    calls = [ln for ln in text.splitlines() if "lapack_" in ln and "custom_call" in ln]
    assert calls
    M = params.centers.shape[0]
    assert not [ln for ln in calls if f"tensor<{k}x{M}x{M}x" in ln]


@pytest.mark.parametrize("item, message", [
    ("improve_restarts=0", "improve_restarts=0: must be at least 1"),
    ("improve_restart_spread=0", "improve_restart_spread=0.0: must be in (0, 10]"),
])
def test_bad_restart_settings_are_one_line_errors(item, message):
    with pytest.raises(UserError, match=message.replace("(", r"\(").replace("]", r"\]")):
        config.with_overrides(config.Config(), [item])
