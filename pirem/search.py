"""Algorithm 1, line 1, as a strategy: pi^a searched for on the approximate model, and searched
again on a corrected one after discovery (the re-planning search), for every kind of
approximate model.

On a differentiable (analytic) model the search is gradient descent from random policies at
once (:mod:`pirem.pia_opt`), in batches while the result does not solve the approximate task,
each restart judged by its return or by its success rate in simulated rollouts with the real
ones' start spread and noise, the kept policy polished (:class:`Search`, :func:`initial_policy`).
On a model that is not differentiable (derived from an MJCF, stepped by MuJoCo) it is PILCO in
simulation (:func:`pilco_in_simulation`), run by the loop it is handed.
"""
from __future__ import annotations

import dataclasses
import json
import os
from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pirem import config, pia_opt, plant as plants, profile, runs, system
from pirem.arrays import device
from pirem.config import Config, Pia, Replan
from pirem.optim import RESTARTS_PER_PROGRAM, select_restarts
from pirem.predict import Nominal
from pirem.types import PolicyParams, TaskArrays
from pirem.warm import from_policy_so_far, rescue_by_polish


def task_arrays(plant: plants.Plant) -> TaskArrays:
    """The task as arrays for the optimisers."""
    t = plant.task
    return TaskArrays(*(device(a, np.float64) for a in (t.start, t.goal, t.cost_width, t.u_max)))


def start_covariance(plant: plants.Plant):
    """The covariance of the prediction's start (Delta x_0 for PI-REM, x_0 for PILCO): one
    measurement's, diag(noise_std^2), plus 1e-8 so that it is positive definite without noise."""
    return device(np.diag(np.asarray(plant.task.noise_std, dtype=np.float64) ** 2 + 1e-8))


def policy_spread(plant: plants.Plant, task: TaskArrays):
    """Initial RBF center spread: the start-goal distance (>= 1) in positions, >= 4 in velocities."""
    spread = np.maximum(np.abs(np.asarray(task.goal) - np.asarray(task.start)), 1.0)
    return device(np.where(np.array(plant.approx.is_velocity), np.maximum(spread, 4.0), spread))


def approximate_task_miss(plant: plants.Plant, nominal: Nominal) -> str | None:
    """The plant's success rule applied to pi^a's trajectory on the approximate model: None when
    it meets it, else how it misses (:func:`pirem.plant.goal_miss`)."""
    xa = np.asarray(nominal.xa)
    return plants.goal_miss(plant, np.arange(len(xa)) * plant.task.ctrl_dt, xa)


def solves_approximate_task(plant: plants.Plant, nominal: Nominal) -> bool:
    return approximate_task_miss(plant, nominal) is None


class Search(NamedTuple):
    """How pi^a is searched for on a differentiable model (:func:`initial_policy`).

    restarts, iters: per stage of the cost-width schedule (restarts that shrink between stages:
    successive halving); attempts: fresh batches while the result does not solve the task;
    noise: the search sees the plant's measurement noise; starts: the simulated rollouts its
    return averages over (each its own start state, noise and, on a model with uncertain
    coefficients, coefficients); success_draws: > 0, each final
    restart is judged by its success rate over that many simulated rollouts with the start
    spread and measurement noise of the real ones, and the task counts as solved at a rate of
    ``success_target`` (0: the lowest return is kept, solved when its nominal succeeds); probe:
    the first batch has a quarter of the restarts in every stage, and the ``attempts`` full
    batches run only while the task is not solved (an easy corrected task costs a quarter);
    polish_iters, polish_starts, polish_lr, polish_rounds: :func:`polish`; warm, warm_iters, warm_jitter:
    :func:`pirem.warm.warm_start`; warm_check: :func:`pirem.warm.warm_start_judged`; continuation*:
    :func:`pirem.warm.continuation`."""

    restarts: tuple
    iters: tuple
    attempts: int
    noise: bool
    starts: int = Pia.starts     # simulated rollouts (start, noise, uncertain coefficients) averaged over
    success_draws: int = 0
    success_target: float = 1.0
    probe: bool = False          # first a batch of a quarter the restarts (>= one group); full ones if short
    polish_iters: int = 0        # > 0 (with success_draws): the kept policy polished (:func:`polish`)
    polish_starts: int = Replan.polish_starts
    polish_lr: float = Replan.polish_lr
    lr: float = Pia.lr           # Adam's step size
    start_std: float = Pia.start_std   # the simulated rollouts' start states, N(start, start_std^2)
    warm: int = 0                # > 0 (with success_draws and a policy to start from): pirem.warm.warm_start
    warm_iters: int = Replan.warm_iters
    warm_jitter: float = Replan.warm_jitter
    warm_check: int = 0          # > 0: the warm start judged after this many steps first (pirem.warm)
    continuation: int = 0        # > 0 (with warm and a model with uncertain coefficients): pirem.warm.continuation
    continuation_iters: int = Replan.continuation_iters
    continuation_starts: int = Replan.continuation_starts
    continuation_attempts: int = Replan.continuation_attempts
    polish_rounds: int = 1       # polishes in a row while each raises the rate short of the target

    def batches(self) -> list[tuple[int | None, tuple]]:
        """(attempt, restarts per stage) of each batch in the order tried: the probe first
        (attempt None: its own random policies), then full batches 0 .. attempts - 1, which
        are the same with or without the probe."""
        # a quarter, but never fewer than one program's group of restarts: a smaller group is a
        # program of another shape, traced and compiled anew, which costs what the probe saves
        quarter = tuple(max(r // 4, min(r, RESTARTS_PER_PROGRAM)) for r in self.restarts)
        probe = [(None, quarter)] if self.probe and quarter != self.restarts else []
        return probe + [(a, self.restarts) for a in range(self.attempts)]


def pia_search(cfg: Config) -> Search:
    """Line 1's search: ``pia.restarts`` random policies through every stage, ``pia.iters`` steps
    each, the lowest return kept, ``pia.attempts`` batches while its nominal fails the task."""
    n, p = len(cfg.width_schedule), cfg.pia
    return Search((p.restarts,) * n, (p.iters,) * n, p.attempts, False, p.starts, lr=p.lr, start_std=p.start_std)


def replan_search(cfg: Config) -> Search:
    """The re-planning search on a corrected model (and ``pia.robust``'s): ``replan.restarts``
    and ``replan.iters`` per stage, the plant's noise inside (``replan.noise``), the restart kept
    the one that succeeds most often in ``replan.success_draws`` simulated rollouts,
    ``replan.attempts`` batches while that rate is below ``replan.success_target``, the kept one
    polished (``replan_polish_*``, :func:`polish`); a re-plan starts from the policy so far
    (``replan.warm*``, :func:`pirem.warm.warm_start`)."""
    r = cfg.replan
    return Search(r.restarts, r.iters, r.attempts, r.noise, r.starts, r.success_draws, r.success_target, r.probe,
                  r.polish_iters, r.polish_starts, r.polish_lr, r.lr, r.start_std, r.warm, r.warm_iters,
                  r.warm_jitter, r.warm_check, r.continuation, r.continuation_iters, r.continuation_starts,
                  r.continuation_attempts, r.polish_rounds)


def success_rates(plant: plants.Plant, cfg: Config, sim, task: TaskArrays, params, key, n_draws: int):
    """Each of R stacked policies' success rate (the plant's rule) on the approximate model, over
    ``n_draws`` rollouts from start + N(0, replan.start_std^2) seen through the plant's
    measurement noise (when ``cfg.noise``), the same draws for every policy: (R,). The
    re-planning search judges its restarts by it."""
    noise = np.asarray(plant.task.noise_std) if cfg.noise else None
    xs = pia_opt.held_out_rollouts(params, sim, task, plant.horizon, key, n_draws, cfg.replan.start_std, noise)
    t = np.arange(xs.shape[2]) * plant.task.ctrl_dt
    ok = [[plants.succeeded(plant, plants.Trajectory(t, x, x, None, None, "ok")) for x in per] for per in xs]
    return np.mean(np.asarray(ok, dtype=float), axis=1)


class Found(NamedTuple):
    """What :func:`initial_policy` returns: the policy, (success_draws > 0) its success rate
    on the approximate model over that many simulated rollouts (else None), and the final
    restarts of the batch it came from, stacked, lowest return first (None where it came from
    no batch of this search: a polish of another's policy, or a search that is not gradient
    descent). Line 1's restarts are a re-plan's second set of starting points
    (:func:`pirem.warm.continuation_init`)."""

    params: PolicyParams
    success_rate: float | None
    restarts: PolicyParams | None = None


PROBE_KEY = 0x9B0BE     # the probe batch's random policies: fold_in(key, PROBE_KEY)
FALLBACK_KEY = 0xFA11   # the point-estimate batch's (``fallback``)
POLISH_KEY = 0x9011     # the polish's simulated rollouts; POLISH_KEY + 1: the draws that judge it


def initial_policy(plant: plants.Plant, cfg: Config, sim: system.Analytic, task: TaskArrays, key,
                   search: Search | None = None, fallback: system.Analytic | None = None,
                   start: PolicyParams | None = None, alternatives: PolicyParams | None = None) -> Found:
    """Algorithm 1, line 1, on a differentiable model: pi^a by gradient descent through it
    (:func:`pia_opt.find_initial_policy`; ``search`` default :func:`pia_search`). pi^a is meant to
    solve the approximate task: when the kept policy of a batch of restarts does not, a fresh
    batch is tried (:meth:`Search.batches`: the probe, then up to ``search.attempts`` full
    ones); the best policy seen is returned either way (by success rate, then return, where
    success_draws > 0; by return otherwise).

    ``start`` (a re-plan: the policy so far; with ``search.warm`` and success_draws > 0): first
    :func:`pirem.warm.from_policy_so_far`; where that meets the success target, no random batch runs. Below
    it, a best policy within reach is polished before another batch (:func:`rescue_by_polish`).
    ``alternatives``: the other final restarts of the search that planned ``start`` (line 1's:
    :attr:`Found.restarts`), a second continuation's starting points.

    ``fallback`` (with success_draws > 0): a second model to search on, for one more full batch
    when every batch's best succeeds in under half the target on ``sim``, e.g. the point
    estimate of an :class:`pirem.uncertain.Uncertain` model whose draws the search cannot
    solve; its policies are judged on ``sim`` like the others."""
    search = search or pia_search(cfg)
    spread, task = policy_spread(plant, task), bounded_task(plant, task)
    noise_std = np.asarray(plant.task.noise_std) if search.noise else None
    judged = search.success_draws > 0
    batch_of = {}    # id of a policy a batch kept -> (it, that batch's final restarts): Found.restarts

    def judge(finals, values):
        if judged:
            rates = success_rates(plant, cfg, sim, task, finals, jax.random.fold_in(key, 0x5CCE55),
                                  search.success_draws)
            i = int(np.lexsort((values, -rates))[0])         # the highest rate, then the lowest return
            kept, score = select_restarts(finals, i), (float(rates[i]), -float(values[i]))
        else:
            kept, score = select_restarts(finals, 0), (0.0, -float(values[0]))
        batch_of[id(kept)] = kept, finals
        return kept, score

    def batch(model, k, restarts, warm=None, every=False):
        """A batch of random restarts through the width schedule, or (``warm``: (init, iters,
        schedule)) the given policies through its own one: the best and its score, and
        (``every``) first all the batch's final policies."""
        init, iters, widths = warm if warm is not None else (None, search.iters, cfg.width_schedule)
        with profile.phase(f"batch of {restarts[0]} restarts"):
            finals, values = pia_opt.find_initial_policy(
                model, task, plant.horizon, k, n_basis=cfg.n_basis, restarts=restarts,
                iters=iters, lr=search.lr, n_starts=search.starts, start_std=search.start_std,
                spread=spread, width_schedule=widths, progress=cfg.progress, noise_std=noise_std,
                init=init)
            with profile.phase("success rates"):
                return (finals, judge(finals, values)) if every else judge(finals, values)

    def solved(params, score):
        if judged:
            return score[0] >= search.success_target
        return solves_approximate_task(plant, sim.nominal(params, task.start, plant.horizon, task.u_max))

    polished = []    # what a polish before another batch returned (:func:`rescue_by_polish`)

    def polish_one(params):
        for found in polished:         # a policy already polished is not polished again
            if found.params is params:
                return found
        polished.append(polish(plant, cfg, sim, task, key, search, params, noise_std))
        return polished[-1]

    rescue = partial(rescue_by_polish, search, polish_one, solved) if judged else None
    best, best_score = None, None
    if start is not None and search.warm > 0 and judged:
        best, best_score = from_policy_so_far(cfg, search, sim, task, plant.horizon, start, key, batch, solved,
                                              rescue, spread, noise_std, alternatives)
    if best is None or not solved(best, best_score):
        best, best_score = random_batches(search, key, lambda k, r: batch(sim, k, r), solved, best, best_score,
                                          rescue)
    best, best_score = fallback_batch(search, fallback, key, batch, best, best_score)
    if search.polish_iters > 0 and judged and best_score[0] < 1.0 and not any(best is f.params for f in polished):
        with profile.phase("polish"):
            return polish(plant, cfg, sim, task, key, search, best, noise_std)
    kept, finals = batch_of.get(id(best), (None, None))
    return Found(best, best_score[0] if judged else None, finals if kept is best else None)


def bounded_task(plant: plants.Plant, task: TaskArrays) -> TaskArrays:
    """The task as the search optimises it: with the plant's ``pirem.pia_bounds`` on the states
    (the search only, not the task's own cost), where it has them."""
    if not plant.task.pia_bounds:
        return task
    bound = [plant.task.pia_bounds.get(s, np.inf) for s in plant.state_names]
    return task._replace(bound=device(bound, np.float64))


def fallback_batch(search: Search, fallback, key, batch, best, best_score):
    """One more full batch of restarts on ``fallback`` (``batch(model, key, restarts)``: of
    :func:`initial_policy`) where the best policy so far succeeds in under half the success
    target; the better of the two kept: (best, its score)."""
    if fallback is None or search.success_draws <= 0 or best_score[0] >= search.success_target / 2:
        return best, best_score
    print(f"pi^a: the best policy succeeds in {100 * best_score[0]:.0f} % of the simulated rollouts; one "
          f"batch of {search.restarts[0]} restarts searched on the point estimate", flush=True)
    params, score = batch(fallback, jax.random.fold_in(key, FALLBACK_KEY), search.restarts)
    return (params, score) if score > best_score else (best, best_score)


def random_batches(search: Search, key, batch, solved, best=None, best_score=None, rescue=None):
    """The batches of random restarts (:meth:`Search.batches`; ``batch(key, restarts) ->
    (params, score)``) in turn, until the best policy seen (``best``, ``best_score`` so far)
    solves the task: (best, its score). ``rescue(params, score) -> (params, score)``: applied to
    the best after each batch that does not solve the task, before the next."""
    batches = search.batches()
    for b, (attempt, restarts) in enumerate(batches):
        k = jax.random.fold_in(key, PROBE_KEY if attempt is None else attempt) if attempt != 0 else key
        params, score = batch(k, restarts)
        if best_score is None or score > best_score:
            best, best_score = params, score
        if not solved(best, best_score) and rescue is not None and b + 1 < len(batches):
            best, best_score = rescue(best, best_score)
        done = solved(best, best_score)
        if search.success_draws > 0 or (not done and b + 1 < len(batches)):
            what = (f"succeeds in {100 * best_score[0]:.0f} % of {search.success_draws} simulated rollouts "
                    f"(target {100 * search.success_target:.0f} %)" if search.success_draws > 0
                    else "does not solve the approximate task")
            more = "" if done or b + 1 == len(batches) else f"; trying {batches[b + 1][1][0]} more restarts"
            print(f"pi^a batch {b + 1} ({restarts[0]} random restarts): the best policy so far {what}{more}",
                  flush=True)
        if done:
            break
    return best, best_score


def polish(plant: plants.Plant, cfg: Config, sim: system.Analytic, task: TaskArrays, key, search: Search,
           params: PolicyParams, noise_std) -> Found:
    """The kept policy of a search, polished: ``search.polish_iters`` Adam steps at the task's
    own width over ``search.polish_starts`` simulated rollouts (:func:`pia_opt.polish_policy`).
    A restart's return averages over ``search.starts`` rollouts only, and the restart kept is
    the best of many by its success rate on the same ``success_draws``, so that rate flatters
    it; the polished and the unpolished policy are therefore judged on ``success_draws`` other
    draws, and the one that succeeds more often there is kept (the polished one on a tie), with
    that rate. On the 120 N/m cart-pole's re-planned policies the polish takes real success from
    0.75-0.82 to 0.88-0.97 (docs/log/results-log.md, "the kept policy polished").

    Up to ``search.polish_rounds`` polishes run in a row: one that raised the rate but left it
    under ``search.success_target`` goes on from the polished policy, on other draws (round r:
    ``POLISH_KEY + 2 r`` and ``+ 1``), which costs a fraction of the continuation or batch of
    restarts that would follow."""
    width = task._replace(width=task.width * cfg.width_schedule[-1])
    rate = None
    for r in range(search.polish_rounds):
        polished, before, after = pia_opt.polish_policy(
            params, sim, width, plant.horizon, jax.random.fold_in(key, POLISH_KEY + 2 * r),
            iters=search.polish_iters, lr=search.polish_lr, n_starts=search.polish_starts,
            start_std=search.start_std, noise_std=noise_std, progress=cfg.progress)
        both = jax.tree.map(lambda a, b: jnp.stack([a, b]), params, polished)
        rates = success_rates(plant, cfg, sim, task, both, jax.random.fold_in(key, POLISH_KEY + 2 * r + 1),
                              search.success_draws)
        keep = int(rates[1] >= rates[0])
        print(f"pi^a polished over {search.polish_starts} simulated rollouts (return {before:.2f} -> {after:.2f}): "
              f"it succeeds in {100 * rates[1]:.0f} % of {search.success_draws} fresh ones, against "
              f"{100 * rates[0]:.0f} % before; {'the polished one' if keep else 'the unpolished one'} kept",
              flush=True)
        params, rate = (polished if keep else params), float(rates[keep])
        if not rates[1] > rates[0] or rate >= search.success_target:
            break
    return Found(params, rate)


def simulated_plant(plant: plants.Plant, own_model: bool = False) -> plants.Plant:
    """A derived approximate model as a plant of its own (same task), so that any method can be
    run on it in simulation. ``own_model``: the simulated plant is its own approximate model too
    (for a method that starts from a given pi^a: its nominal is then the simulated one)."""
    return dataclasses.replace(plant, model=plant.derived, derived=plant.derived if own_model else None,
                               name=f"{plant.name}-derived")


def pilco_in_simulation(plant: plants.Plant, cfg: Config, run_path: str, runner: Callable,
                        sub: str = runs.pia_search_name(), start: PolicyParams | None = None):
    """Algorithm 1, line 1, on a model that is not differentiable (MuJoCo): PILCO on the
    simulated model, at most ``cfg.pia.sim_rollouts`` simulated rollouts, by ``runner``
    (:func:`pirem.loop.run`) in ``RUN_DIR/SUB`` (a run directory of its own; a re-plan has its
    own). A search a kill interrupted is resumed; one that finished is reused. Returns its final
    policy, which solves the derived task unless the search ran out of rollouts (then said).

    ``start``: a re-plan's policy so far. The search is then PILCO+pi^a from it (its first
    simulated rollout runs ``start``, and the policy search starts there) rather than PILCO
    from random controls, which on a model corrected by a friction can leave the joint at rest
    in every simulated rollout, so that the dynamics GP sees no motion. Discovery is off inside
    the search: it runs on the model it diagnoses."""
    out = os.path.join(run_path, sub)
    inner = config.replace(cfg, {"max_rollouts": cfg.pia.sim_rollouts, "eval.rollouts": 0, "discover": "off"})
    method = "pilco" if start is None else "pilco+pia"
    summary_file = os.path.join(out, runs.SUMMARY)
    if os.path.isfile(summary_file):
        with open(summary_file) as f:
            s = json.load(f)
    else:
        how = "PILCO" if start is None else "PILCO+pi^a from the policy so far"
        print(f"pi^a: {how} on the derived model (the plant without {plant.derived_marks}), "
              f"at most {inner.max_rollouts} simulated rollouts, in {out}", flush=True)
        resume = out if os.path.isfile(os.path.join(out, runs.CONFIG)) else None
        s = runner(simulated_plant(plant, own_model=start is not None), inner, None if resume else out,
                   plots=False, method=method, resume=resume, label="  pi^a search: simulated rollout", pia=start)
    if not s["solved"]:
        print(f"pi^a: PILCO did not solve the derived model in {s['rollouts']} simulated rollouts; "
              f"using its last policy", flush=True)
    return runs.load_policy_file(os.path.join(out, runs.FINAL_POLICY))


def find_pia(plant: plants.Plant, cfg: Config, sim, task: TaskArrays, run_path: str, runner: Callable) -> Found:
    """Algorithm 1, line 1: gradient descent through a differentiable approximate model,
    else PILCO in simulation on it. ``cfg.pia.robust`` (an ablation) uses the re-planning
    search (:func:`replan_search`, with the plant's noise when ``replan.noise``) for it."""
    if sim.differentiable:
        search = replan_search(cfg) if cfg.pia.robust else pia_search(cfg)
        return initial_policy(plant, cfg, sim, task, jax.random.PRNGKey(cfg.seed), search)
    return Found(pilco_in_simulation(plant, cfg, run_path, runner), None)



def pia_verdict(plant: plants.Plant, nominal: Nominal, seconds: float) -> str:
    """The log line for pi^a: whether its own trajectory on the approximate model meets the
    task's success rule (when every restart failed, the loop still starts from the best)."""
    miss = approximate_task_miss(plant, nominal)
    found = f"pi^a found on the approximate model '{plant.approx.name}' in {seconds:.1f} s"
    if miss is None:
        return f"{found}; its own trajectory there meets the success rule"
    return (f"{found}, but it does NOT solve the approximate task: its own trajectory there {miss}; the real "
            f"rollouts start from this best policy found")
