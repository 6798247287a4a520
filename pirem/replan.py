"""Discovery inside Algorithm 1, the loop's side: after a failed real rollout, diagnose every
real rollout so far (:func:`pirem.discovery.discover`); if effects are accepted, correct the
approximate model (f^a + effects), re-plan pi^a on it (lines 1-2 again, the re-planning search
of :mod:`pirem.search`), and re-express every earlier rollout's data against the new nominal.
"""
from __future__ import annotations

import time

import jax

from pirem import discovery, effects as fx, plant as plants, profile, runs, search, system, uncertain
from pirem.approx import rigid
from pirem.config import Config
from pirem.diagnose import Problem
from pirem.state import LoopState, Setup, all_data, with_prior_mean
from pirem.types import PolicyParams, TaskArrays


def discover_after(setup: Setup, state: LoopState, traj: plants.Trajectory, n: int):
    """After failed rollout n: diagnose every real rollout so far against the current approximate
    model (:func:`pirem.discovery.discover`). If effects are accepted, correct the model and
    re-plan pi^a on it (:func:`apply_finding`); the finding is written before the next rollout,
    the re-planned pi^a with it. Returns (setup, state, whether the model changed)."""
    plant = setup.plant
    trajs = state.trajs + (traj,)
    with profile.phase("discovery"):
        found = discovery.discover(Problem.for_plant(plant), trajs, setup.cfg.seed)
    print(f"  discovery after rollout {n} ({found.seconds:.1f} s): "
          + (found.error or "; ".join(discovery.describe(e) for e in found.accepted) or _none_accepted(found)),
          flush=True)
    state = state._replace(discovery_time=state.discovery_time + found.seconds,
                           learning_time=state.learning_time + found.seconds)
    record = found.as_json()
    if not found.accepted:
        setup.rundir.write_json(runs.discovery_name(n), record)
        return setup, state, False
    t = time.perf_counter()
    with profile.phase("re-plan"):
        setup, state, model_success = apply_finding(setup, state, record, n)
    record["replan_s"] = time.perf_counter() - t
    record["replan_model_success_rate"] = model_success
    setup.rundir.write_npz(runs.pia_name(n), **state.params._asdict())
    setup.rundir.write_json(runs.discovery_name(n), record)
    drawn = setup.cfg.replan.param_spread > 0 and setup.sim.differentiable and \
        bool(drawn_effects(record["accepted"], derived=setup.plant.derived is not None))
    spread = ", the effects drawn from their intervals" if drawn else ""
    rate = "" if model_success is None else \
        f"; it succeeds in {100 * model_success:.0f} % of {setup.cfg.replan.success_draws} simulated rollouts{spread}"
    print(f"  pi^a re-planned on '{setup.plant.approx.name}' in {record['replan_s']:.1f} s{rate}", flush=True)
    return setup, state._replace(trajs=trajs, replan_time=state.replan_time + record["replan_s"]), True


def _none_accepted(found: discovery.Finding) -> str:
    """The log line of a diagnosis that accepted nothing: what it reported and why each was left out."""
    if not found.rejected:
        return "no effect the data carries"
    return "nothing accepted; left to the residual GP: " + "; ".join(
        f"{r['effect']} on {r['joint']} ({r['why']})" for r in found.rejected[:3]) + \
        (f"; {len(found.rejected) - 3} more" if len(found.rejected) > 3 else "")


def apply_finding(setup: Setup, state: LoopState, found: dict, n: int, replanned: PolicyParams | None = None):
    """The approximate model plus the effects ``found`` accepted after rollout n, pi^a re-planned on
    it (or ``replanned``, when resuming), its nominal, and the data re-expressed against it.
    Returns (setup, state, the re-planned pi^a's success rate on the corrected model, or None
    when it was not measured: resumed, or a derived model)."""
    new = discovery.accepted_effects(found["accepted"], n)
    plant = discovery.corrected_after(setup.plant, new, n)
    sim = system.for_plant(plant, setup.cfg.approx_max_substep_s, setup.cfg.derived)
    params, model_success = replanned, None
    if params is None and sim.differentiable:
        params, model_success, _ = replan(setup.plant, plant, sim, found["accepted"], setup.cfg, setup.task,
                                          jax.random.fold_in(jax.random.PRNGKey(setup.cfg.seed), 1000 + n),
                                          start=state.params, alternatives=setup.pia_restarts)
    elif params is None:
        params = search.pilco_in_simulation(plant, setup.cfg, setup.rundir.path, setup.runner,
                                            runs.pia_search_name(n), start=state.params)
    nominal = with_prior_mean(setup.cfg, setup.method, sim, sim.nominal(params, setup.task.start, plant.horizon,
                                                                         setup.task.u_max))
    setup = setup._replace(plant=plant, sim=sim, nominal=nominal)
    effects = state.effects + new
    gp_from = state.gp_from if setup.cfg.replan.keep_data else n
    X, Y = all_data(setup, state.trajs[gp_from:])
    return setup, state._replace(params=params, prediction=None, X=X, Y=Y, effects=effects, gp_from=gp_from,
                                 learn_times={"gp_fit_s": 0.0, "policy_opt_s": 0.0}), model_success


def replan(before: plants.Plant, corrected: plants.Plant, sim, accepted: list[dict], cfg: Config,
           task: TaskArrays, key, start: PolicyParams | None = None,
           alternatives: PolicyParams | None = None) -> search.Found:
    """pi^a re-planned on ``sim``, the differentiable model of ``corrected`` (the plant ``before``
    plus the effects ``accepted``): :func:`pirem.search.initial_policy` with
    :func:`pirem.search.replan_search` on :func:`search_model`, from ``start`` (the policy so
    far: the search's warm start; ``alternatives``, line 1's final restarts: a second
    continuation's starting points) and random policies, and the point estimate ``sim`` as its
    fallback where the two differ."""
    searched = search_model(before, sim, accepted, cfg)
    return search.initial_policy(corrected, cfg, searched, task, key, search.replan_search(cfg),
                                 fallback=sim if searched is not sim else None, start=start,
                                 alternatives=alternatives)


def search_model(before: plants.Plant, sim, accepted: list[dict], cfg: Config):
    """The model the re-planning search runs on: ``sim`` (the plant ``before`` corrected by
    ``accepted``) with the accepted force effects' coefficients drawn from their intervals
    (``cfg.replan.param_spread``; :mod:`pirem.uncertain`), or ``sim`` itself. For a derived
    model's differentiable copy the draws act as forces on the copy of ``before``'s MjModel (the
    joints' effects: an actuator's effect stays at its fit, in the corrected arrays); MuJoCo
    itself (``derived = mujoco``) takes no draws."""
    if cfg.replan.param_spread <= 0 or not sim.differentiable:
        return sim
    if before.derived is None:
        return uncertain.uncertain(sim, before.approx, accepted, cfg.replan.param_spread)
    drawn = drawn_effects(accepted, derived=True)
    if not drawn:
        return sim
    held = [a.effect for a in discovery.accepted_effects([e for e in accepted if e not in drawn], 0)]
    try:   # the copy of the MjModel with every accepted effect but the drawn ones
        base = rigid.copy(fx.corrected_mjmodel(before.derived, held), before.approx)
    except ValueError:
        return sim
    return uncertain.uncertain(sim, base, accepted, cfg.replan.param_spread, joints_only=True)


def drawn_effects(accepted: list[dict], derived: bool) -> list[dict]:
    """The effects of ``accepted`` whose coefficients the re-planning search draws from their
    intervals (:func:`pirem.uncertain.drawn`; ``derived``: on a derived model's copy)."""
    return [e for e in accepted if uncertain.drawn(e["effect"], joints_only=derived)]
