"""A re-plan's first tries, from the policy so far, before any random policy (the re-planning
search of :func:`pirem.search.initial_policy`): the warm start, judged early
(:func:`warm_start_judged`), and where it falls short on a model with uncertain coefficients,
the continuation that grows the new effects in (:func:`continuation`); a best policy within
reach of the target polished before anything else runs (:func:`rescue_by_polish`). ``search``
is always a :class:`pirem.search.Search`."""
from __future__ import annotations

import jax
import numpy as np

from pirem import pia_opt, policy, profile
from pirem.arrays import device
from pirem.config import Config
from pirem.types import PolicyParams, TaskArrays


def rescue_by_polish(search, polish_one, solved, params, score):
    """A best policy below the success target but at half of it or more, polished
    (``polish_one(params) -> Found``, :func:`pirem.search.polish`) before another batch of restarts runs: a
    polish costs a fraction of a batch, and takes such a policy past the target more often
    than not (on the 50 N/m cart-pole: 73 % to 97 %, 83 % to 94 %). Returns (params, score)."""
    if search.polish_iters <= 0 or solved(params, score) or score[0] < search.success_target / 2:
        return params, score
    with profile.phase("polish"):
        found = polish_one(params)
    return found.params, (found.success_rate, score[1])


def from_policy_so_far(cfg: Config, search, sim, task: TaskArrays, horizon: int, start: PolicyParams,
                       key, batch, solved, rescue, spread, noise_std, alternatives: PolicyParams | None = None):
    """A re-plan's first tries, before any random policy (``batch(model, key, restarts, warm)``,
    ``solved`` and ``rescue`` of :func:`pirem.search.initial_policy`): the warm start (:func:`warm_start`),
    its best polished where within reach (:func:`rescue_by_polish`), and where that falls
    short on a model with uncertain coefficients, the continuation (:func:`continuation`), its
    best rescued the same way, up to ``search.continuation_attempts`` times while short, each
    from other starting points (:func:`continuation_init`: the second from ``alternatives``,
    line 1's other restarts, where given). Returns the best policy of them and its score."""
    can_continue = search.continuation > 0 and sim.draw_coefs(key, 1) is not None
    with profile.phase("warm start"):
        warm = warm_start(cfg, search, start, jax.random.fold_in(key, WARM_KEY + 1))
        best, best_score, steps = warm_start_judged(
            search, warm, lambda part, every=False: batch(sim, jax.random.fold_in(key, WARM_KEY), (search.warm,),
                                                         part, every), can_continue)
    print(f"pi^a warm start from the policy so far ({search.warm} starts, {steps} steps at the task's width): "
          f"the best succeeds in {100 * best_score[0]:.0f} % of {search.success_draws} simulated rollouts "
          f"(target {100 * search.success_target:.0f} %)"
          + ("; left there for the continuation" if steps < search.warm_iters and not solved(best, best_score)
             else ""), flush=True)
    best, best_score = rescue(best, best_score)
    if solved(best, best_score) or not can_continue:
        return best, best_score
    for attempt in range(search.continuation_attempts):
        with profile.phase("continuation"):
            k = jax.random.fold_in(key, CONTINUATION_KEY + 2 * attempt)
            init, what = continuation_init(search, start, jax.random.fold_in(k, 1),
                                           alternatives if attempt == 1 else None)
            params, score = batch(sim, k, (search.warm,),
                                  continuation(cfg, search, sim, task, horizon, init, k, spread, noise_std))
        print(f"pi^a continuation {attempt + 1} from {what} (the new effects grown in "
              f"{search.continuation} steps of {search.continuation_iters} Adam steps): the best succeeds in "
              f"{100 * score[0]:.0f} % of the simulated rollouts", flush=True)
        best, best_score = rescue(*((params, score) if score > best_score else (best, best_score)))
        if solved(best, best_score):
            break
    return best, best_score


WARM_KEY = 0xA4A3   # a re-plan's warm start: its simulated rollouts; WARM_KEY + 1: its perturbations
CONTINUATION_KEY = 0xC0471   # a re-plan's continuation: its simulated rollouts; + 1: its perturbations
#                              (attempt a: CONTINUATION_KEY + 2 a)


WARM_PROMISE = 0.25   # a warm start judged after warm_check steps goes on at this share of the target or more


def warm_start_judged(search, warm: tuple, run, can_continue: bool) -> tuple:
    """The warm start (``warm``: :func:`warm_start`'s; ``run(warm, every=False)``: a batch of
    :func:`pirem.search.initial_policy` on it), judged after ``search.warm_check`` of its steps first (where
    that is fewer): at the success target it stops there (the wall spring: 100 % after 100
    steps on seeds 0-4); where a continuation can follow (``can_continue``) and its best
    succeeds in under ``WARM_PROMISE`` of the target's rate it stops too, the correction too
    large for it (the 50 N/m tether: 0 % after all 250 steps on 4 of 5 seeds, 0-2 % after 100
    on all 5), and the continuation takes over from the policy so far. Otherwise the rest of
    the steps start from every policy where the first ones ended, on the same simulated
    rollouts, Adam's state afresh. Returns (best, score, the steps run)."""
    init, (iters,), widths = warm
    if not 0 < search.warm_check < iters:
        return (*run(warm), iters)
    finals, (best, best_score) = run((init, (search.warm_check,), widths), every=True)
    if best_score[0] >= search.success_target or (can_continue and
                                                  best_score[0] < WARM_PROMISE * search.success_target):
        return best, best_score, search.warm_check
    params, score = run((finals, (iters - search.warm_check,), widths))
    return (params, score, iters) if score > best_score else (best, best_score, iters)


def warm_start(cfg: Config, search, start: PolicyParams, key) -> tuple:
    """A re-plan's first try, as a batch's ``warm`` argument (init, iters, width schedule): the
    policy so far and ``search.warm`` - 1 perturbations of it (:func:`pirem.policy.perturbed`,
    ``search.warm_jitter``), ``search.warm_iters`` Adam steps at the task's own width and bound
    only (the last stage of the width schedule), judged like a batch's restarts. A small
    correction (the pendulum's wall spring) leaves the policy near a solution that this finds
    at a fraction of a random batch's cost; a large one (the cart-pole's tether) does not, and
    the random batches follow as before."""
    init = policy.perturbed(start, key, search.warm, search.warm_jitter)
    return init, (search.warm_iters,), (cfg.width_schedule[-1],)


def continuation_init(search, start: PolicyParams, key, alternatives: PolicyParams | None = None) -> tuple:
    """The ``search.warm`` policies a continuation starts from, and what they are (for the log):
    the policy so far and perturbations of it (:func:`pirem.policy.perturbed`, from ``key``); or,
    given ``alternatives`` (stacked: the final restarts of the search that planned the policy
    so far, lowest return first), those but the policy so far itself, up to ``search.warm``,
    then perturbations of the policy so far in the places left.

    Which policy follows the new effects in is a lottery: on the tethered cart-poles, often one
    of the eight perturbations or none, and where none does, the other restarts of line 1's
    search (other swing-ups) often do (2 of the 3 re-plans where two sets of perturbations
    failed: docs/timings.md, the re-planning search)."""
    pert = policy.perturbed(start, key, search.warm, search.warm_jitter)
    if alternatives is None:
        return pert, "the policy so far"
    same = np.all(np.asarray(alternatives.centers) == np.asarray(start.centers), axis=(1, 2)) & \
        np.all(np.asarray(alternatives.targets) == np.asarray(start.targets), axis=(1, 2))
    others = np.flatnonzero(~same)[: search.warm]
    if others.size == 0:
        return pert, "the policy so far"
    n_pert = search.warm - others.size
    init = jax.tree.map(lambda a, p: device(np.concatenate([np.asarray(a)[others], np.asarray(p)[1:1 + n_pert]])),
                        alternatives, pert)
    return init, (f"line 1's {others.size} other restart{'s' * (others.size > 1)}"
                  + (f" and {n_pert} perturbation{'s' * (n_pert > 1)} of the policy so far" if n_pert else ""))


def continuation(cfg: Config, search, sim, task: TaskArrays, horizon: int, init: PolicyParams, key,
                 spread, noise_std) -> tuple:
    """A re-plan's second try, where the warm start falls short, as a batch's ``warm`` argument:
    the new effects grown in from nothing (continuation in the model). The ``search.warm``
    stacked policies ``init`` (:func:`continuation_init`) are optimised ``search.continuation_iters`` Adam
    steps on the corrected model with its effects' coefficient draws scaled by
    alpha = 1/n, 2/n, ..., 1 (n = ``search.continuation``; every force effect is zero at zero
    coefficients, so alpha = 0 is the model the policy so far was planned on, but for an
    actuator's effect on a derived copy, which stays at its fit: :func:`pirem.replan.search_model`), at the width of
    the schedule's second-last stage, over ``search.continuation_starts`` simulated rollouts
    (a path to follow, not yet the policy kept), each step from where the last ended; the batch then runs
    ``search.warm_iters`` steps at the task's own width and alpha = 1, and is judged like any.
    A large correction (the cart-pole's 50 N/m tether) moves the swing-up out of the policy's
    basin in one step, and random restarts rarely find the new one; growing it keeps the
    policy in a basin that moves with alpha (``docs/timings.md``, the re-planning search)."""
    params = init
    width = cfg.width_schedule[-2] if len(cfg.width_schedule) > 1 else cfg.width_schedule[-1]
    n = search.continuation
    for j in range(1, n + 1):
        with profile.phase(f"alpha {j} of {n}"):
            params, _ = pia_opt.find_initial_policy(
                sim, task, horizon, key, n_basis=cfg.n_basis, restarts=(search.warm,),
                iters=(search.continuation_iters,), lr=search.lr, n_starts=search.continuation_starts,
                start_std=search.start_std,
                spread=spread, width_schedule=(width,), progress=cfg.progress, noise_std=noise_std, init=params,
                coef_scale=j / n)
    return params, (search.warm_iters,), (cfg.width_schedule[-1],)
