"""The pi^a search optimises R restarts as one program (optim.adam_chunk_restarts): each restart's
result must be the one it gets alone (optim.adam_chunk on pia_opt.approx_return), to 1e-10, and
the program must not hold a batched LAPACK call (jaxlib 0.10 can deadlock on one inside a
compiled loop: see pia_opt.restart_returns)."""
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pirem import optim, pia_opt, plant as plants, policy, system
from pirem.search import policy_spread, task_arrays

MODEL = "models/pendulum_wall.xml"


def _search_problem(restarts: int, horizon: int = 20, n_starts: int = 3):
    p = plants.load(MODEL)
    sim = system.for_plant(p, 0.02)
    task = task_arrays(p)
    task = task._replace(width=4.0 * task.width)   # the search's first, widest stage: a live gradient
    params = policy.init_params(jax.random.PRNGKey(3), task.start, policy_spread(p, task), 10, n=restarts)
    x0s = task.start[None] + 0.05 * jax.random.normal(jax.random.PRNGKey(4), (n_starts, 2))
    noise = 0.01 * jax.random.normal(jax.random.PRNGKey(5), (n_starts, horizon, 2))
    return sim, task, params, x0s, noise, horizon


def _fresh(params, lr, restarts):
    return optim.OptState(params, jax.vmap(optim.adam(lr).init)(params), params,
                          jnp.full(restarts, jnp.inf, dtype=jnp.float64))


def _alone(loss, lr, steps, p_r):
    return jax.jit(lambda s: optim.adam_chunk(loss, lr, steps, s))(
        optim.OptState(p_r, optim.adam(lr).init(p_r), p_r, jnp.asarray(jnp.inf)))


def _assert_states_close(alone, together_r, rtol):
    for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(together_r)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=rtol, atol=rtol)


@pytest.mark.slow
def test_restarts_as_one_program_equal_each_restart_alone():
    """One step: values, gradients and the new parameters to 1e-10. Fifteen steps: the values
    to 1e-9, the parameters to 1e-6 (the gradients agree to ~1e-12 relative, not bit for bit:
    the batched program sums in another order, and a closed-loop swing-up's gradient amplifies
    that difference over the steps)."""
    R, lr = 4, 0.05
    sim, task, params, x0s, noise, H = _search_problem(R)
    loss = lambda p: pia_opt.approx_return(p, sim, task, x0s, H, noise)  # noqa: E731
    for steps, rtol, v_rtol in ((1, 1e-10, 1e-10), (15, 1e-6, 1e-9)):
        together, values = pia_opt.pia_chunk(_fresh(params, lr, R), sim, task, x0s, H, steps, lr, noise)
        assert values.shape == (R, steps)
        for r in range(R):
            alone, v_r = _alone(loss, lr, steps, jax.tree.map(lambda a: a[r], params))
            np.testing.assert_allclose(values[r], v_r, rtol=v_rtol, atol=v_rtol)
            _assert_states_close(alone, jax.tree.map(lambda x: x[r], together), rtol)
    # the search made progress: every restart's best value is below its first one
    assert np.all(np.asarray(together.best_value) < values[:, 0])


def test_the_restart_program_holds_no_batched_lapack_call():
    R = 8
    sim, task, params, x0s, noise, H = _search_problem(R)
    text = pia_opt.pia_chunk.lower(_fresh(params, 0.05, R), sim, task, x0s, H, 2, 0.05, noise).as_text()
    calls = [ln for ln in text.splitlines() if "lapack_" in ln and "custom_call" in ln]
    assert calls, "expected the policies' Cholesky factorisations in the program"
    for ln in calls:
        # operands of a batched call have a leading restart dimension: tensor<8x10x10xf64>
        assert f"tensor<{R}x" not in ln, ln


@pytest.mark.slow
def test_restarts_split_over_threads_equal_one_program():
    """optim.on_cores runs contiguous groups of restarts on threads: restart for restart the
    one-program result (one step: 1e-10), in the original order, with a last group shorter than
    the others; and the same result whatever the number of threads (the groups, not the cores,
    fix the programs)."""
    R, lr = 5, 0.05
    sim, task, params, x0s, noise, H = _search_problem(R)
    fn = lambda s: pia_opt.pia_chunk(s, sim, task, x0s, H, 1, lr, noise)  # noqa: E731
    one, v_one = fn(_fresh(params, lr, R))
    split, v_split = optim.on_cores(fn, _fresh(params, lr, R), workers=2, group=2)   # 2, 2, 1
    np.testing.assert_allclose(v_split, v_one, rtol=1e-10, atol=1e-10)
    _assert_states_close(one, split, 1e-10)
    serial, v_serial = optim.on_cores(fn, _fresh(params, lr, R), workers=1, group=2)
    np.testing.assert_array_equal(np.asarray(v_serial), np.asarray(v_split))
    for a, b in zip(jax.tree.leaves(serial), jax.tree.leaves(split)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_restarts_that_go_on_are_chosen_on_fresh_starts():
    """Between the stages of the successive halving, the restarts with the lowest of these held-out
    returns go on: each must be pia_opt.approx_return of that restart on the fresh start states
    and noise draws."""
    R = 3
    sim, task, params, x0s, noise, H = _search_problem(R)
    key = jax.random.PRNGKey(7)
    held = pia_opt.held_out_returns(params, sim, task, H, key, 6, 0.05, 0.01 * np.ones(2), workers=2)
    x6, w6 = pia_opt.start_draws(jax.random.fold_in(key, 0x5E1EC7), task, 6, 0.05, H, 0.01 * np.ones(2))
    for r in range(R):
        ref = pia_opt.approx_return(jax.tree.map(lambda a: a[r], params), sim, task, x6, H, w6)
        np.testing.assert_allclose(held[r], ref, rtol=1e-10)


def test_held_out_rollouts_equal_each_policy_rolled_out_alone():
    """pia_opt.held_out_rollouts (the re-planning search's success rates come from it) must be, for
    every policy and draw, the closed loop of that policy alone on that start and noise, to 1e-10."""
    R, n = 3, 4
    sim, task, params, _, _, H = _search_problem(R)
    key = jax.random.PRNGKey(11)
    xs = pia_opt.held_out_rollouts(params, sim, task, H, key, n, 0.05, 0.01 * np.ones(2), workers=2)
    assert xs.shape == (R, n, H + 1, 2)
    x0s, noise = pia_opt.start_draws(key, task, n, 0.05, H, 0.01 * np.ones(2))
    for r in range(R):
        p_r = jax.tree.map(lambda a: a[r], params)
        for j in range(n):
            alone, _ = sim.closed_loop(p_r, x0s[j], H, task.u_max, noise[j])
            np.testing.assert_allclose(xs[r, j], np.asarray(alone), rtol=1e-10, atol=1e-10)


@pytest.mark.slow
def test_successive_halving_keeps_the_restarts_with_the_lowest_held_out_returns(monkeypatch):
    """restarts (6, 3, 2): each narrower stage starts from the restarts with the lowest held-out
    returns at the task's width, and the result is the last stage's, sorted by return."""
    p = plants.load(MODEL)
    sim, task = system.for_plant(p, 0.02), task_arrays(p)
    seen = []
    real = pia_opt.held_out_returns

    def spy(params, *a, **k):
        out = real(params, *a, **k)
        seen.append((np.asarray(params.centers), out))
        return out

    monkeypatch.setattr(pia_opt, "held_out_returns", spy)
    runs_ = []
    real_run = optim.run_chunks
    monkeypatch.setattr(pia_opt, "run_chunks", lambda fn, s, *a: runs_.append(np.asarray(s.params.centers)) or real_run(fn, s, *a))
    finals, values = pia_opt.find_initial_policy(sim, task, 20, jax.random.PRNGKey(0), n_basis=5, restarts=(6, 3, 2),
                                               iters=(50, 50, 50), lr=0.03, n_starts=2, start_std=0.05,
                                               spread=policy_spread(p, task), progress=False)
    assert [c.shape[0] for c in runs_] == [6, 3, 2] and len(seen) == 2
    for (before, held), after in zip(seen, runs_[1:]):
        keep = np.argsort(held, kind="stable")[: after.shape[0]]
        np.testing.assert_array_equal(after, before[keep])
    assert values.shape == (2,) and values[0] <= values[1] and finals.centers.shape[0] == 2


@pytest.mark.parametrize("setting, message", [
    ("replan_restarts=64,16", "expected 3 whole numbers >= 1, one per stage of width_schedule"),
    ("replan_restarts=8,16,4", "may only shrink"),
    ("replan_iters=250,0.5,500", "expected 3 whole numbers"),
    ("replan_success_target=1.5", "must be a rate in [0, 1]"),
    ("replan_polish_iters=-1", "must be 0 (no polish) or more"),
    ("replan_polish_starts=0", "must be at least 1"),
    ("replan_polish_lr=0", "must be a positive step size"),
])
def test_bad_re_planning_search_settings_are_one_line_errors(setting, message):
    from pirem.config import Config, with_overrides
    from pirem.errors import UserError
    with pytest.raises(UserError, match=re.escape(message)):
        with_overrides(Config(), [setting])
    cfg = with_overrides(Config(), ["replan_restarts=32,8,4", "replan_iters=100,100,200"])
    assert cfg.replan.restarts == (32, 8, 4) and all(isinstance(v, int) for v in cfg.replan.iters)


def test_the_probe_batch_comes_first_and_leaves_the_full_batches_unchanged():
    """replan_probe: a quarter of the restarts first; the full batches after it are the ones a
    search without the probe runs (same attempts, so the same random policies)."""
    from pirem.config import Config, with_overrides
    from pirem.search import replan_search
    on = replan_search(Config())
    off = replan_search(with_overrides(Config(), ["replan_probe=false"]))
    assert on.batches()[0] == (None, (16, 4, 4))   # at least a group of RESTARTS_PER_PROGRAM
    assert on.batches()[1:] == off.batches() == [(a, (64, 16, 8)) for a in range(Config().replan.attempts)]


@pytest.mark.parametrize("rate_on_sim, expect_fallback", [(0.1, True), (0.5, False)])
def test_fallback_batch_runs_only_when_the_search_is_hopeless(monkeypatch, rate_on_sim, expect_fallback):
    """search.initial_policy's ``fallback`` model gets one more batch only when the best policy
    succeeds in under half the target; its policies are judged by the same success rate (on
    ``sim``) and kept only if better."""
    from pirem import search as srch
    from pirem.config import Config

    p = plants.load(MODEL)
    sim, task = system.for_plant(p, 0.02), task_arrays(p)
    point = system.for_plant(p, 0.01)         # another model, standing in for the point estimate
    calls, last = [], {}

    def fake_search(model, task_, horizon, key, **kw):
        calls.append(model)
        last["model"] = model
        params = policy.init_params(key, task.start, policy_spread(p, task), 5, n=2)
        return params, np.array([1.0, 2.0])

    def fake_rates(plant, cfg, judge, task_, params, key, n):
        assert judge is sim
        return np.array([0.6, 0.0]) if last["model"] is point else np.array([rate_on_sim, 0.0])

    monkeypatch.setattr(srch.pia_opt, "find_initial_policy", fake_search)
    monkeypatch.setattr(srch, "success_rates", fake_rates)
    search = srch.Search((4, 4, 4), (1, 1, 1), 1, False, 2, 8, 0.8, False)
    found = srch.initial_policy(p, Config(progress=False), sim, task, jax.random.PRNGKey(0), search, fallback=point)
    assert calls == ([sim, point] if expect_fallback else [sim])
    assert found.success_rate == (0.6 if expect_fallback else rate_on_sim)


def test_polish_lowers_the_return_on_its_own_draws_and_reports_it():
    """pia_opt.polish_policy: the returned policy's return on the polish's draws (recomputed here
    with pia_opt.approx_return on the same draws, to 1e-10) is the 'after' it reports, below
    the 'before', which is the starting policy's return on those draws."""
    sim, task, params, _, _, horizon = _search_problem(1)
    start = jax.tree.map(lambda a: a[0], params)
    key, noise_std = jax.random.PRNGKey(11), np.full(2, 0.01)
    polished, before, after = pia_opt.polish_policy(start, sim, task, horizon, key, iters=50, lr=0.03, n_starts=4,
                                                  start_std=0.05, noise_std=noise_std, progress=False)
    x0s, noise = pia_opt.start_draws(key, task, 4, 0.05, horizon, noise_std)
    ret = lambda p: float(pia_opt.approx_return(p, sim, task, x0s, horizon, noise))  # noqa: E731
    np.testing.assert_allclose(before, ret(start), rtol=1e-10)
    np.testing.assert_allclose(after, ret(polished), rtol=1e-10)
    assert after < before - 1e-3


@pytest.mark.parametrize("rates, rate_kept, expect_polished", [((0.7, 0.9), 0.9, True), ((0.9, 0.7), 0.9, False),
                                                                ((0.8, 0.8), 0.8, True)])
def test_the_polished_policy_is_kept_only_if_it_succeeds_as_often_on_fresh_draws(monkeypatch, rates, rate_kept,
                                                                                 expect_polished):
    """search.initial_policy polishes the kept policy (Search.polish_iters > 0) and keeps the
    polished one only where it succeeds at least as often on draws that neither the search nor
    the polish saw, and reports that rate; a policy that already succeeds in every judged
    rollout, or polish_iters = 0, is returned as searched."""
    from pirem import search as srch
    from pirem.config import Config

    p = plants.load(MODEL)
    sim, task = system.for_plant(p, 0.02), task_arrays(p)
    searched = policy.init_params(jax.random.PRNGKey(0), task.start, policy_spread(p, task), 5, n=2)
    marker = jax.tree.map(lambda a: a[0] + 1.0, searched)
    polishes, judged = [], []

    def fake_search(model, task_, horizon, key, **kw):
        return searched, np.array([1.0, 2.0])

    def fake_polish(params, model, task_, horizon, key, **kw):
        polishes.append(kw["n_starts"])
        return marker, 2.0, 1.0

    def fake_rates(plant, cfg, judge, task_, params, key, n):
        judged.append(key)      # the search's batch judged first, then the polish
        return np.array([selection_rate, 0.0]) if len(judged) == 1 else np.array(rates)

    monkeypatch.setattr(srch.pia_opt, "find_initial_policy", fake_search)
    monkeypatch.setattr(srch.pia_opt, "polish_policy", fake_polish)
    monkeypatch.setattr(srch, "success_rates", fake_rates)
    search = srch.Search((4, 4, 4), (1, 1, 1), 1, False, 2, 8, 0.5, False, polish_iters=50, polish_starts=16)
    selection_rate = 0.75
    found = srch.initial_policy(p, Config(progress=False), sim, task, jax.random.PRNGKey(0), search)
    assert polishes == [16] and len(judged) == 2 and not np.array_equal(judged[0], judged[1])
    kept = jax.tree.leaves(found.params)[0]
    assert np.array_equal(kept, jax.tree.leaves(marker)[0]) == expect_polished
    assert found.success_rate == rate_kept
    for selection_rate, s in ((1.0, search), (0.75, search._replace(polish_iters=0))):
        polishes.clear(), judged.clear()
        found = srch.initial_policy(p, Config(progress=False), sim, task, jax.random.PRNGKey(0), s)
        assert polishes == [] and found.success_rate == selection_rate


def test_refined_restarts_equal_each_policy_polished_alone():
    """pia_opt.refine_policies (a re-plan's warm start: several policies on the cores at once)
    gives each policy what pia_opt.polish_policy gives it alone, on the same draws: its return
    before to 1e-10; after 50 steps the return and the parameters to 1e-5 (the batched
    program sums in another order, and the descent amplifies it, as above)."""
    sim, task, params, _, _, horizon = _search_problem(4)
    key, noise_std = jax.random.PRNGKey(12), np.full(2, 0.01)
    kw = dict(iters=50, lr=0.03, n_starts=3, start_std=0.05, noise_std=noise_std, progress=False)
    best, before, after = pia_opt.refine_policies(params, sim, task, horizon, key, workers=2, **kw)
    for r in range(4):
        one = jax.tree.map(lambda a, r=r: a[r], params)
        alone, b, a = pia_opt.polish_policy(one, sim, task, horizon, key, **kw)
        _assert_states_close(alone, jax.tree.map(lambda x, r=r: x[r], best), 1e-5)
        np.testing.assert_allclose(before[r], b, rtol=1e-10)
        np.testing.assert_allclose(after[r], a, rtol=1e-5)


@pytest.mark.parametrize("warm, warm_rate, expect", [(4, 0.9, ["warm"]), (4, 0.3, ["warm", "probe", "full"]),
                                                     (0, None, ["probe", "full"])])
def test_a_re_plan_tries_the_policy_so_far_first(monkeypatch, warm, warm_rate, expect):
    """search.initial_policy with a policy to start from (a re-plan) and Search.warm = 4: first
    that policy and three perturbations of it (policy.perturbed), warm_iters steps at the task's
    own width only; at the success target nothing else runs, below it the probe and the full
    batch of random policies follow (and the warm start's best is kept where it beats theirs:
    0.3 against 0.2 here); warm = 0: only the random batches."""
    from pirem import search as srch
    from pirem.config import Config

    p = plants.load(MODEL)
    sim, task = system.for_plant(p, 0.02), task_arrays(p)
    start = policy.init_params(jax.random.PRNGKey(5), task.start, policy_spread(p, task), 5)
    calls = []

    def fake_search(model, task_, horizon, key, **kw):
        init = kw.get("init")
        calls.append("warm" if init is not None else ("probe" if kw["restarts"][0] == 8 else "full"))
        if init is not None:
            assert kw["width_schedule"] == (Config().width_schedule[-1],) and kw["iters"] == (50,)
            np.testing.assert_array_equal(init.targets[0], start.targets)          # the policy itself first
            assert all(not np.array_equal(init.targets[i], start.targets) for i in (1, 2, 3))
            return init, np.arange(4.0)
        params = policy.init_params(key, task.start, policy_spread(p, task), 5, n=2)
        return params, np.array([1.0, 2.0])

    def fake_rates(plant, cfg, judge, task_, params, key, n):
        return np.array([0.0, warm_rate, 0.0, 0.0]) if calls[-1] == "warm" else np.array([0.2, 0.0])

    monkeypatch.setattr(srch.pia_opt, "find_initial_policy", fake_search)
    monkeypatch.setattr(srch, "success_rates", fake_rates)
    search = srch.Search((32, 16, 8), (1, 1, 1), 1, False, 2, 8, 0.8, True, warm=warm, warm_iters=50)
    found = srch.initial_policy(p, Config(progress=False), sim, task, jax.random.PRNGKey(0), search, start=start)
    assert calls == expect
    assert found.success_rate == (warm_rate if warm else 0.2)


def test_the_first_policies_given_take_the_place_of_the_first_random_ones():
    """pia_opt.find_initial_policy(init=...) with k = 2 policies given of 4 restarts (Adam's step
    size 0, so every policy stays where it starts): the search's policies are the two given and
    two of the four random ones the same key gives without them."""
    sim, task, params, _, _, horizon = _search_problem(2)
    p = plants.load(MODEL)
    kw = dict(n_basis=10, restarts=(4, 4, 4), iters=(50, 50, 50), lr=0.0, n_starts=2, start_std=0.05,
              spread=policy_spread(p, task), progress=False)
    plain, _ = pia_opt.find_initial_policy(sim, task, horizon, jax.random.PRNGKey(9), **kw)
    given, _ = pia_opt.find_initial_policy(sim, task, horizon, jax.random.PRNGKey(9), init=params, **kw)
    rows = lambda ps: {tuple(np.asarray(t).ravel()) for t in ps.targets}  # noqa: E731
    assert rows(params) <= rows(given)
    assert len(rows(given) - rows(params)) == 2 and rows(given) - rows(params) <= rows(plain)


@pytest.mark.parametrize("cont_rate, expect", [(0.9, ["warm"] + ["alpha"] * 4 + ["final", "polish"]),
                                               (0.5, ["warm"] + ["alpha"] * 4 + ["final", "polish"]),
                                               (0.1, ["warm"] + (["alpha"] * 4 + ["final"]) * 2
                                                + ["probe", "full", "polish"])])
def test_a_re_plan_grows_the_new_effects_in_where_the_warm_start_falls_short(monkeypatch, cont_rate, expect):
    """search.initial_policy on a model with uncertain coefficients, the warm start below the
    target: the continuation (pirem.warm.continuation) runs the same policies with the draws scaled
    by alpha = 1/4 .. 4/4 at the schedule's second-last width, each from where the last ended,
    then the task's own width at alpha = 1, judged; at the target no random batch runs (the
    kept policy polished at the end, as always below a rate of 1); at half the target or more
    its best is polished before any random batch, and at the target then nothing else runs
    (the polish not repeated); below half the target a second continuation (continuation_attempts
    = 2) from line 1's other restarts (``alternatives``, the policy so far left out, the place left
    filled by a perturbation), then the random batches."""
    from pirem import search as srch, warm
    from pirem.config import Config
    from pirem.discovery import corrected_plant
    from pirem.replan import search_model

    spring = {"effect": "spring", "joint": "slider", "params": {"stiffness": 50.0, "rest_position": 0.0},
              "interval_95": {"stiffness": [47.0, 53.0]}}
    p = plants.load("cartpole_spring_50")
    corrected = corrected_plant(p, [spring], 1)
    cfg = Config(progress=False)
    sim, task = system.for_plant(corrected, 0.02), task_arrays(p)
    unc = search_model(p, sim, [spring], cfg)
    start = policy.init_params(jax.random.PRNGKey(5), task.start, policy_spread(p, task), 5)
    others = policy.init_params(jax.random.PRNGKey(6), task.start, policy_spread(p, task), 5, n=3)
    alternatives = jax.tree.map(lambda a, b: jnp.concatenate([a[:1], b[None], a[1:]]), others, start)
    calls, scales, inits = [], [], []

    def fake_search(model, task_, horizon, key, **kw):
        init = kw.get("init")
        if init is None:
            calls.append("probe" if kw["restarts"][0] == 8 else "full")
            return policy.init_params(key, task.start, policy_spread(p, task), 5, n=2), np.array([1.0, 2.0])
        scale = kw.get("coef_scale", 1.0)
        if kw["width_schedule"] == (cfg.width_schedule[-2],):
            calls.append("alpha")
            scales.append(scale)
            inits.append(init)
            moved = jax.tree.map(lambda a: a + 1.0, init)
            return moved, np.arange(4.0)
        assert kw["width_schedule"] == (cfg.width_schedule[-1],) and scale == 1.0
        calls.append("final" if calls and calls[-1] == "alpha" else "warm")
        return init, np.arange(4.0)

    def fake_rates(plant, cfg_, judge, task_, params, key, n):
        if len(params.targets) == 2:        # a polish's two policies, or a random batch
            return np.array([0.5, 0.85]) if calls[-1] in ("final", "polish") else np.array([0.2, 0.0])
        return np.array([0.3, 0, 0, 0]) if calls[-1] == "warm" else np.array([cont_rate, 0, 0, 0])

    def fake_polish(params, sim_, task_, horizon, key, **kw):
        calls.append("polish")
        return params, 20.0, 18.0

    monkeypatch.setattr(srch.pia_opt, "find_initial_policy", fake_search)
    monkeypatch.setattr(srch.pia_opt, "polish_policy", fake_polish)
    monkeypatch.setattr(srch, "success_rates", fake_rates)
    search = srch.Search((32, 16, 8), (1, 1, 1), 1, False, 2, 8, 0.8, True, polish_iters=10, warm=4,
                         warm_iters=50, continuation=4, continuation_iters=7, continuation_attempts=2)
    found = srch.initial_policy(p, cfg, unc, task, jax.random.PRNGKey(0), search, start=start,
                                alternatives=alternatives)
    assert calls == expect
    assert scales == [0.25, 0.5, 0.75, 1.0] * (2 if cont_rate < 0.4 else 1)
    np.testing.assert_array_equal(inits[0].targets[0], start.targets)          # from the policy so far
    np.testing.assert_array_equal(inits[1].targets, inits[0].targets + 1.0)     # each from the last
    if cont_rate < 0.4:                 # the second: line 1's other restarts, then a perturbation
        second = inits[4]
        np.testing.assert_array_equal(second.targets[:3], others.targets)
        k = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(0), warm.CONTINUATION_KEY + 2), 1)
        np.testing.assert_array_equal(second.targets[3], policy.perturbed(start, k, 4, search.warm_jitter).targets[1])
    assert found.success_rate == 0.85


@pytest.mark.parametrize("can_continue, first_rate, expect_iters", [
    (False, 0.1, [100, 150]), (True, 0.1, [100]), (True, 0.3, [100, 150]), (False, 0.85, [100]), (True, 0.85, [100])])
def test_a_warm_start_is_judged_early(can_continue, first_rate, expect_iters):
    """warm.warm_start_judged: judged after warm_check steps; at the target (0.8) it stops
    there; below WARM_PROMISE of it (0.1 < 0.25 * 0.8) it stops where a continuation can take
    over, and goes on where none can; in between, the rest of the steps run from every policy
    where the first ended, the better of the two parts kept."""
    from pirem import search as srch, warm
    search = srch.Search((32, 16, 8), (1, 1, 1), 1, False, 2, 8, 0.8, True, warm=4, warm_iters=250, warm_check=100)
    init = jax.tree.map(lambda a: jnp.stack([a] * 4), policy.init_params(jax.random.PRNGKey(0), jnp.zeros(2),
                                                                          jnp.ones(2), 3))
    calls = []

    def run(warm, every=False):
        params, (iters,), widths = warm
        calls.append((iters, params))
        finals = jax.tree.map(lambda a: a + 1.0, params)
        score = (first_rate if len(calls) == 1 else 0.9, -1.0)
        best = jax.tree.map(lambda a: a[0], finals)
        return (finals, (best, score)) if every else (best, score)

    best, score, steps = warm.warm_start_judged(search, (init, (250,), (1.0,)), run, can_continue)
    assert [c[0] for c in calls] == expect_iters and steps == sum(expect_iters)
    if len(calls) == 2:
        np.testing.assert_array_equal(calls[1][1].targets, init.targets + 1.0)   # where the first part ended
        assert score[0] == 0.9
    else:
        assert score[0] == first_rate


@pytest.mark.parametrize("rates, expect_rounds, expect_rate", [
    ([(0.5, 0.7), (0.7, 0.9)], 2, 0.9),      # raised but short: a second round, from the polished one
    ([(0.5, 0.85)], 1, 0.85),                 # at the target after one
    ([(0.5, 0.4)], 1, 0.5),                   # no better: the unpolished one, no second round
    ([(0.5, 0.6), (0.6, 0.7), (0.7, 0.75)], 3, 0.75)])   # polish_rounds = 3 at most
def test_a_polish_that_raises_the_rate_short_of_the_target_goes_on(monkeypatch, rates, expect_rounds, expect_rate):
    """search.polish with polish_rounds = 3: each round starts where the kept policy of the last
    ended, on its own draws; it stops at the target, or where a round did not raise the rate."""
    from pirem import search as srch
    from pirem.config import Config
    p = plants.load("cartpole_spring_50")
    task = task_arrays(p)
    start = policy.init_params(jax.random.PRNGKey(5), task.start, policy_spread(p, task), 5)
    seen, keys = [], []

    def fake_polish(params, sim_, task_, horizon, key, **kw):
        seen.append(np.asarray(params.targets))
        keys.append(np.asarray(jax.random.key_data(key) if hasattr(jax.random, "key_data") else key))
        return jax.tree.map(lambda a: a + 1.0, params), 20.0, 18.0

    monkeypatch.setattr(srch.pia_opt, "polish_policy", fake_polish)
    monkeypatch.setattr(srch, "success_rates", lambda *a: np.array(rates[len(seen) - 1]))
    search = srch.Search((8,), (1,), 1, False, 2, 8, 0.8, polish_iters=10, polish_rounds=3)
    found = srch.polish(p, Config(progress=False), None, task, jax.random.PRNGKey(0), search, start, None)
    assert len(seen) == expect_rounds and found.success_rate == expect_rate
    for r in range(1, len(seen)):
        np.testing.assert_array_equal(seen[r], seen[r - 1] + 1.0)                 # from the polished one
        assert not np.array_equal(keys[r], keys[r - 1])                           # on other draws
    kept = np.asarray(found.params.targets)
    np.testing.assert_allclose(kept, np.asarray(start.targets) + (expect_rounds if rates[-1][1] > rates[-1][0]
                                                                     else expect_rounds - 1), rtol=0, atol=1e-12)
