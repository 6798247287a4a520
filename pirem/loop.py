"""Algorithm 1 of the paper as named phases over a loop state.

    1: learn pi^a on the approximate model            -> find_pia
    2: targets Delta x_g,t = x_g - x^a_t; pi^1 = pi^a  -> prepare (the nominal trajectory)
    3: while the task is not learned:                 -> run
    4:     apply pi^n to the real robot                -> real_rollout
    5:     X^d = X^r - X^a                             -> Method.data
    6:     learn the residual GP (eq. 7)               -> learn_from (dataset.fit_gp)
    7-10:  improve pi by gradients on eqs. (11)-(12)   -> learn_from (Method.improve)

With discovery (``Config.discover``, on by default for PI-REM), a failed rollout is first
diagnosed (:func:`discover_after`, :mod:`pirem.discovery`): if the data carries effects the
approximate model lacks, they are added to it (f^a + effects), pi^a is re-planned on the
corrected model (lines 1-2 again), every earlier rollout's data is re-expressed against the
new nominal, and the next rollout is the new pi^a's; otherwise lines 5-10 run as usual.

A :class:`Method` is chosen once: PI-REM, or the baselines PILCO (a GP of the full dynamics,
first rollout with random controls) and PILCO+pi^a (the same, first rollout with pi^a). They
run through the same loop, optimizer, policy, cost, GP and stopping rule, so that only the
model of the real system differs. The state between rollouts is a :class:`LoopState`;
resuming a killed run restores one from the run directory (:func:`restore`).
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pirem import dataset, discovery, learn, plant as plants, plots as plotting, policy, runs, system, uncertain
from pirem.config import Config
from pirem.cost import saturating_cost
from pirem.diagnose import Problem, corrected_model
from pirem.diagnose.problem import with_constants
from pirem.diagnose.effects import corrected_mjmodel, from_params
from pirem.errors import UserError
from pirem.predict import Nominal, propagate, propagate_state
from pirem.types import Gaussian, PolicyParams


# --- the methods ----------------------------------------------------------------------------

class Method(NamedTuple):
    """What differs between PI-REM and the baselines, chosen once per run.

    name: as on the command line; uses_pia: the first rollout is pi^a's (else random
    controls, and the policy search starts from a random RBF policy); residual: the GP
    learns the residual of eq. (7) (else the full dynamics); data(traj, nominal) -> (X, Y):
    Algorithm 1's line 5; improve(setup, params, post, key) -> (params, prediction): lines 7-10."""

    name: str
    uses_pia: bool
    residual: bool
    data: Callable
    improve: Callable


def _improve_pirem(setup, params, post, key):
    """Lines 7-10 of PI-REM: eqs. (11)-(12) on the residual GP around the nominal trajectory."""
    cfg, nom, x0, task = setup.cfg, setup.nominal, setup.start, setup.task
    params, _ = learn.improve_policy(params, post, nom, x0, task, iters=cfg.policy_iters, lr=cfg.policy_lr,
                                     progress=cfg.progress, saturated_schedule=cfg.width_schedule,
                                     restarts=cfg.improve_restarts, key=key,
                                     restart_spread=cfg.improve_restart_spread)
    return params, propagate(params, post, nom, x0, task.goal, task.width, task.u_max)


def _improve_pilco(setup, params, post, key):
    """PILCO's policy improvement: the same optimizer on the full-dynamics GP's prediction."""
    cfg, x0, task, H = setup.cfg, setup.start, setup.task, setup.plant.horizon
    params, _ = learn.improve_policy_pilco(params, post, x0, task, H, iters=cfg.policy_iters, lr=cfg.policy_lr,
                                           progress=cfg.progress, saturated_schedule=cfg.width_schedule,
                                           restarts=cfg.improve_restarts, key=key,
                                           restart_spread=cfg.improve_restart_spread)
    return params, propagate_state(params, post, x0, task.goal, task.width, task.u_max, H)


METHODS = {
    "pirem": Method("pirem", True, True, dataset.residual_data, _improve_pirem),
    "pilco": Method("pilco", False, False, dataset.dynamics_data, _improve_pilco),
    "pilco+pia": Method("pilco+pia", True, False, dataset.dynamics_data, _improve_pilco),
}


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise UserError(f"--method {name}: unknown method; valid: {', '.join(METHODS)}")
    return METHODS[name]


# --- what a run holds fixed, and what it carries from rollout to rollout -----------------------

class Setup(NamedTuple):
    """Fixed for a whole run once lines 1-2 are done."""

    plant: plants.Plant
    cfg: Config
    method: Method
    rundir: runs.RunDir
    sim: object                  # the approximate model (pirem.system)
    task: learn.TaskArrays
    nominal: Nominal | None      # pi^a's (x^a, u^a); None for PILCO
    start: Gaussian              # the prediction's start: Delta x_0 (PI-REM) or x_0 (PILCO)
    first_policy: Callable       # the controller of rollout 1: pi^a, or random controls
    simulation_time: float       # s spent finding pi^a (line 1)
    label: str
    discover: bool = False       # diagnose failed rollouts and correct the approximate model
    wall0: float = 0.0           # time.perf_counter() at the run's start, less the wall time carried over


class LoopState(NamedTuple):
    """What one rollout hands to the next."""

    params: PolicyParams         # the policy of the next rollout
    prediction: object           # its predicted trajectory (None before any data)
    X: np.ndarray | None         # every rollout's GP data so far
    Y: np.ndarray | None
    learn_times: dict            # GP fit and policy optimisation seconds that produced params
    learning_time: float         # their sum over the run
    rows: tuple                  # the metrics rows of the rollouts done
    solved: bool
    trajs: tuple = ()            # the real rollouts learned from (their data: Method.data, current nominal)
    effects: tuple = ()          # discovered effects in the approximate model (report.json entries)
    discovery_time: float = 0.0  # s of diagnosis (learning time)
    replan_time: float = 0.0     # s of re-planning pi^a on corrected models (simulation time)
    gp_from: int = 0             # the GP learns from trajs[gp_from:] (replan_keep_data false: since the re-plan)


# --- lines 1-2: pi^a and the nominal trajectory -------------------------------------------------

def task_arrays(plant: plants.Plant) -> learn.TaskArrays:
    """The task as arrays for the optimisers."""
    t = plant.task
    return learn.TaskArrays(jnp.asarray(t.start), jnp.asarray(t.goal), jnp.asarray(t.cost_width), jnp.asarray(t.u_max))


def policy_spread(plant: plants.Plant, task: learn.TaskArrays):
    """Initial RBF center spread: the start-goal distance (>= 1) in positions, >= 4 in velocities."""
    spread = jnp.maximum(jnp.abs(task.goal - task.start), 1.0)
    return jnp.where(jnp.array(plant.approx.is_velocity), jnp.maximum(spread, 4.0), spread)


def solves_approximate_task(plant: plants.Plant, nominal: Nominal) -> bool:
    """The plant's success rule applied to pi^a's trajectory on the approximate model."""
    xa = np.asarray(nominal.xa)
    t = np.arange(len(xa)) * plant.task.ctrl_dt
    return plants.succeeded(plant, plants.Trajectory(t, xa, xa, np.asarray(nominal.ua), xa[:1], "ok"))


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
    polish_iters, polish_starts, polish_lr: :func:`polish`."""

    restarts: tuple
    iters: tuple
    attempts: int
    noise: bool
    starts: int = 8              # simulated rollouts (start, noise, uncertain coefficients) averaged over
    success_draws: int = 0
    success_target: float = 1.0
    probe: bool = False          # first a batch of a quarter the restarts (>= one group); the full ones if it falls short
    polish_iters: int = 0        # > 0 (with success_draws): the kept policy polished (:func:`polish`)
    polish_starts: int = 64
    polish_lr: float = 0.01

    def batches(self) -> list[tuple[int | None, tuple]]:
        """(attempt, restarts per stage) of each batch in the order tried: the probe first
        (attempt None: its own random policies), then full batches 0 .. attempts - 1, which
        are the same with or without the probe."""
        # a quarter, but never fewer than one program's group of restarts: a smaller group is a
        # program of another shape, traced and compiled anew, which costs what the probe saves
        quarter = tuple(max(r // 4, min(r, learn.RESTARTS_PER_PROGRAM)) for r in self.restarts)
        probe = [(None, quarter)] if self.probe and quarter != self.restarts else []
        return probe + [(a, self.restarts) for a in range(self.attempts)]


def pia_search(cfg: Config) -> Search:
    """Line 1's search: ``pia_restarts`` random policies through every stage, ``pia_iters`` steps
    each, the lowest return kept, ``pia_attempts`` batches while its nominal fails the task."""
    n = len(cfg.width_schedule)
    return Search((cfg.pia_restarts,) * n, (cfg.pia_iters,) * n, cfg.pia_attempts, False, cfg.pia_starts)


def replan_search(cfg: Config) -> Search:
    """The re-planning search on a corrected model (and ``pia_robust``'s): ``replan_restarts``
    and ``replan_iters`` per stage, the plant's noise inside (``replan_noise``), the restart kept
    the one that succeeds most often in ``replan_success_draws`` simulated rollouts,
    ``replan_attempts`` batches while that rate is below ``replan_success_target``, the kept one
    polished (``replan_polish_*``, :func:`polish`)."""
    return Search(cfg.replan_restarts, cfg.replan_iters, cfg.replan_attempts, cfg.replan_noise, cfg.replan_starts,
                  cfg.replan_success_draws, cfg.replan_success_target, cfg.replan_probe, cfg.replan_polish_iters,
                  cfg.replan_polish_starts, cfg.replan_polish_lr)


def success_rates(plant: plants.Plant, cfg: Config, sim, task: learn.TaskArrays, params, key, n_draws: int):
    """Each of R stacked policies' success rate (the plant's rule) on the approximate model, over
    ``n_draws`` rollouts from start + N(0, pia_start_std^2) seen through the plant's measurement
    noise (when ``cfg.noise``), the same draws for every policy: (R,)."""
    noise = np.asarray(plant.task.noise_std) if cfg.noise else None
    xs = learn.held_out_rollouts(params, sim, task, plant.horizon, key, n_draws, cfg.pia_start_std, noise)
    t = np.arange(xs.shape[2]) * plant.task.ctrl_dt
    ok = [[plants.succeeded(plant, plants.Trajectory(t, x, x, None, None, "ok")) for x in per] for per in xs]
    return np.mean(np.asarray(ok, dtype=float), axis=1)


class Found(NamedTuple):
    """What :func:`initial_policy` returns: the policy, and (success_draws > 0) its success rate
    on the approximate model over that many simulated rollouts (else None)."""

    params: PolicyParams
    success_rate: float | None


PROBE_KEY = 0x9B0BE     # the probe batch's random policies: fold_in(key, PROBE_KEY)
FALLBACK_KEY = 0xFA11   # the point-estimate batch's (``fallback``)
POLISH_KEY = 0x9011     # the polish's simulated rollouts; POLISH_KEY + 1: the draws that judge it
IMPROVE_KEY = 0x1A9B0  # the policy improvement's restarts (improve_key)


def initial_policy(plant: plants.Plant, cfg: Config, sim: system.Analytic, task: learn.TaskArrays, key,
                   search: Search | None = None, fallback: system.Analytic | None = None) -> Found:
    """Algorithm 1, line 1, on a differentiable model: pi^a by gradient descent through it
    (:func:`learn.find_initial_policy`; ``search`` default :func:`pia_search`). pi^a is meant to
    solve the approximate task: when the kept policy of a batch of restarts does not, a fresh
    batch is tried (:meth:`Search.batches`: the probe, then up to ``search.attempts`` full
    ones); the best policy seen is returned either way (by success rate, then return, where
    success_draws > 0; by return otherwise).

    ``fallback`` (with success_draws > 0): a second model to search on, for one more full batch
    when every batch's best succeeds in under half the target on ``sim``, e.g. the point
    estimate of an :class:`pirem.uncertain.Uncertain` model whose draws the search cannot
    solve; its policies are judged on ``sim`` like the others."""
    search = search or pia_search(cfg)
    spread = policy_spread(plant, task)
    if plant.task.pia_bounds:     # pirem.pia_bounds: the search only, not the task's own cost
        bound = [plant.task.pia_bounds.get(s, np.inf) for s in plant.state_names]
        task = task._replace(bound=jnp.asarray(bound, dtype=jnp.float64))
    noise_std = np.asarray(plant.task.noise_std) if search.noise else None

    def batch(model, k, restarts):
        finals, values = learn.find_initial_policy(
            model, task, plant.horizon, k, n_basis=cfg.n_basis, restarts=restarts,
            iters=search.iters, lr=cfg.pia_lr, n_starts=search.starts, start_std=cfg.pia_start_std,
            spread=spread, width_schedule=cfg.width_schedule, progress=cfg.progress, noise_std=noise_std)
        if search.success_draws > 0:
            rates = success_rates(plant, cfg, sim, task, finals, jax.random.fold_in(key, 0x5CCE55), search.success_draws)
            i = int(np.lexsort((values, -rates))[0])         # the highest rate, then the lowest return
            return learn.select_restarts(finals, i), (float(rates[i]), -float(values[i]))
        return learn.select_restarts(finals, 0), (0.0, -float(values[0]))

    def solved(params, score):
        if search.success_draws > 0:
            return score[0] >= search.success_target
        return solves_approximate_task(plant, sim.nominal(params, task.start, plant.horizon, task.u_max))

    best, best_score = None, None
    batches = search.batches()
    for b, (attempt, restarts) in enumerate(batches):
        k = jax.random.fold_in(key, PROBE_KEY if attempt is None else attempt) if attempt != 0 else key
        params, score = batch(sim, k, restarts)
        if best_score is None or score > best_score:
            best, best_score = params, score
        if solved(best, best_score):
            break
        if b + 1 < len(batches):
            what = (f"succeeds in {100 * best_score[0]:.0f} % of {search.success_draws} simulated rollouts "
                    f"(target {100 * search.success_target:.0f} %)" if search.success_draws > 0
                    else "does not solve the approximate task")
            print(f"pi^a batch {b + 1}: the best policy {what}; trying {batches[b + 1][1][0]} more "
                  f"restarts", flush=True)
    if fallback is not None and search.success_draws > 0 and best_score[0] < search.success_target / 2:
        print(f"pi^a: the best policy succeeds in {100 * best_score[0]:.0f} % of the simulated rollouts; one "
              f"batch of {search.restarts[0]} restarts searched on the point estimate", flush=True)
        params, score = batch(fallback, jax.random.fold_in(key, FALLBACK_KEY), search.restarts)
        if score > best_score:
            best, best_score = params, score
    if search.polish_iters > 0 and search.success_draws > 0 and best_score[0] < 1.0:
        return polish(plant, cfg, sim, task, key, search, best, noise_std)
    return Found(best, best_score[0] if search.success_draws > 0 else None)


def polish(plant: plants.Plant, cfg: Config, sim: system.Analytic, task: learn.TaskArrays, key, search: Search,
           params: PolicyParams, noise_std) -> Found:
    """The kept policy of a search, polished: ``search.polish_iters`` Adam steps at the task's
    own width over ``search.polish_starts`` simulated rollouts (:func:`learn.polish_policy`).
    A restart's return averages over ``search.starts`` rollouts only, and the restart kept is
    the best of many by its success rate on the same ``success_draws``, so that rate flatters
    it; the polished and the unpolished policy are therefore judged on ``success_draws`` other
    draws, and the one that succeeds more often there is kept (the polished one on a tie), with
    that rate. Measured on the 120 N/m cart-pole's re-planned policies (docs/results.md,
    seventh measurement): real success 0.75-0.82 before, 0.88-0.97 after."""
    width = task._replace(width=task.width * cfg.width_schedule[-1])
    polished, before, after = learn.polish_policy(
        params, sim, width, plant.horizon, jax.random.fold_in(key, POLISH_KEY), iters=search.polish_iters,
        lr=search.polish_lr, n_starts=search.polish_starts, start_std=cfg.pia_start_std, noise_std=noise_std,
        progress=cfg.progress)
    both = jax.tree.map(lambda a, b: jnp.stack([a, b]), params, polished)
    rates = success_rates(plant, cfg, sim, task, both, jax.random.fold_in(key, POLISH_KEY + 1), search.success_draws)
    keep = int(rates[1] >= rates[0])
    print(f"pi^a polished over {search.polish_starts} simulated rollouts (return {before:.2f} -> {after:.2f}): "
          f"it succeeds in {100 * rates[1]:.0f} % of {search.success_draws} fresh ones, against "
          f"{100 * rates[0]:.0f} % before; {'the polished one' if keep else 'the unpolished one'} kept", flush=True)
    return Found(polished if keep else params, float(rates[keep]))


def simulated_plant(plant: plants.Plant, own_model: bool = False) -> plants.Plant:
    """A derived approximate model as a plant of its own (same task), so that any method can be
    run on it in simulation. ``own_model``: the simulated plant is its own approximate model too
    (for a method that starts from a given pi^a: its nominal is then the simulated one)."""
    return dataclasses.replace(plant, model=plant.derived, derived=plant.derived if own_model else None,
                               name=f"{plant.name}-derived")


def pilco_in_simulation(plant: plants.Plant, cfg: Config, run_path: str, sub: str = "pia_search",
                        start: PolicyParams | None = None):
    """Algorithm 1, line 1, on a model that is not differentiable (MuJoCo): PILCO on the
    simulated model (the seed's own route), at most ``cfg.pia_sim_rollouts`` simulated
    rollouts, in ``RUN_DIR/SUB`` (a run directory of its own; a re-plan has its own). A search
    a kill interrupted is resumed; one that finished is reused. Returns its final policy, which
    solves the derived task unless the search ran out of rollouts (then said).

    ``start``: a re-plan's policy so far. The search is then PILCO+pi^a from it (its first
    simulated rollout runs ``start``, and the policy search starts there), not PILCO from random
    controls: on a model corrected by a friction, random controls can leave the joint at rest in
    every simulated rollout, so the dynamics GP sees no motion and the search never leaves the
    start (arm_friction seed 3: 15 simulated rollouts at the cost's ceiling; docs/results.md,
    eighth measurement). Discovery is off inside the search: it runs on the model it diagnoses."""
    out = os.path.join(run_path, sub)
    inner = dataclasses.replace(cfg, max_rollouts=cfg.pia_sim_rollouts, eval_rollouts=0, discover="off")
    method = "pilco" if start is None else "pilco+pia"
    summary_file = os.path.join(out, "summary.json")
    if os.path.isfile(summary_file):
        with open(summary_file) as f:
            s = json.load(f)
    else:
        how = "PILCO" if start is None else "PILCO+pi^a from the policy so far"
        print(f"pi^a: {how} on the derived model (the plant without {plant.derived_marks}), "
              f"at most {inner.max_rollouts} simulated rollouts, in {out}", flush=True)
        resume = out if os.path.isfile(os.path.join(out, "config.json")) else None
        s = run(simulated_plant(plant, own_model=start is not None), inner, None if resume else out, plots=False,
                method=method, resume=resume, label="  pi^a search: simulated rollout", pia=start)
    if not s["solved"]:
        print(f"pi^a: PILCO did not solve the derived model in {s['rollouts']} simulated rollouts; "
              f"using its last policy", flush=True)
    return runs.load_policy_file(os.path.join(out, "policies", "final.npz"))


def find_pia(plant: plants.Plant, cfg: Config, sim, task: learn.TaskArrays, run_path: str):
    """Algorithm 1, line 1: gradient descent through a differentiable approximate model,
    else PILCO in simulation on it. ``cfg.pia_robust`` (an ablation) uses the re-planning
    search (:func:`replan_search`, with the plant's noise when ``replan_noise``) for it."""
    if sim.differentiable:
        search = replan_search(cfg) if cfg.pia_robust else pia_search(cfg)
        return initial_policy(plant, cfg, sim, task, jax.random.PRNGKey(cfg.seed), search).params
    return pilco_in_simulation(plant, cfg, run_path)


def random_policy(rng: np.random.Generator, u_max: float):
    """PILCO's first rollout: controls drawn uniformly from [-u_max, u_max] each step."""
    return lambda x: float(rng.uniform(-u_max, u_max))


def prepare(plant, cfg, method: Method, rundir: runs.RunDir, done, label: str,
            pia: PolicyParams | None = None) -> tuple[Setup, PolicyParams]:
    """Lines 1-2 (for the methods that use pi^a): pi^a (``pia`` when given, else found), its
    nominal trajectory, the first controller. Returns the run's :class:`Setup` and the policy
    the search starts from."""
    sim, task = system.for_plant(plant, cfg.approx_max_substep_s), task_arrays(plant)
    noise_cov = jnp.diag(jnp.asarray(plant.task.noise_std) ** 2 + 1e-8)
    d = len(plant.state_names)
    if method.uses_pia:
        t = time.perf_counter()
        params = find_pia(plant, cfg, sim, task, rundir.path) if pia is None else pia
        nominal = sim.nominal(params, task.start, plant.horizon, task.u_max)
        simulation_time = done[0].get("simulation_time_s", 0.0) if done else time.perf_counter() - t
        if not done and pia is None:
            print(f"pi^a found on the approximate model '{plant.approx.name}' in {simulation_time:.1f} s")
        first = policy.controller(params, plant.task.u_max)
    else:
        params = policy.init_params(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 1), task.start,
                                    policy_spread(plant, task), cfg.n_basis)
        nominal, simulation_time = None, 0.0
        first = random_policy(np.random.default_rng([cfg.seed, 1]), plant.task.u_max)
    start = Gaussian(jnp.zeros(d), noise_cov) if method.residual else Gaussian(task.start, noise_cov)
    setup = Setup(plant, cfg, method, rundir, sim, task, nominal, start, first, simulation_time, label,
                  discovers(cfg, method))
    return setup, params


def discovers(cfg: Config, method: Method) -> bool:
    """Whether this run diagnoses its failed rollouts: ``cfg.discover`` (auto: PI-REM only), for
    a method that starts from pi^a (analytic or derived approximate model alike)."""
    want = cfg.discover == "on" or (cfg.discover == "auto" and method.name == "pirem")
    if want and not method.uses_pia:
        raise UserError(f"--discover with --method {method.name}: discovery re-plans pi^a, which this "
                        f"method does not use; use pirem or pilco+pia")
    return want


# --- lines 4-10: one real rollout, and learning from it -----------------------------------------

def real_cost(plant: plants.Plant, traj: plants.Trajectory) -> float:
    """sum_t c(x_t) of eq. (1) on the true states of a real rollout."""
    c = jax.vmap(saturating_cost, in_axes=(0, None, None))(
        jnp.asarray(traj.x_true), jnp.asarray(plant.task.goal), jnp.asarray(plant.task.cost_width))
    return float(jnp.sum(c))


def predicted_states(setup: Setup, prediction):
    """The real-state prediction (mean (N+1, d), cov) for the coming rollout, or (None, None).
    PI-REM: x^a + Delta x (before any data, the approximate model itself, x^a);
    PILCO: the state prediction of the dynamics GP (none before the first data)."""
    if setup.method.residual:
        xa = np.asarray(setup.nominal.xa)
        if prediction is None:
            return xa, None
        return xa + np.asarray(prediction.mean), np.asarray(prediction.cov)
    if prediction is None:
        return None, None
    return np.asarray(prediction.mean), np.asarray(prediction.cov)


def _rms(a, b):
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def metrics_row(setup: Setup, state: LoopState, n: int, traj, x_pred) -> dict:
    """The metrics.jsonl row of rollout n."""
    cfg, X, pred = setup.cfg, state.X, state.prediction
    return {"rollout": n, "real_cost": real_cost(setup.plant, traj), "success": plants.succeeded(setup.plant, traj),
            "status": traj.status, "predicted_J": None if pred is None else float(jnp.sum(pred.cost)),
            "rms_prediction_error": None if x_pred is None else _rms(traj.x_true, x_pred[: len(traj.x_true)]),
            "n_data": 0 if X is None else int(X.shape[0]),
            "n_gp_points": 0 if X is None else min(int(X.shape[0]), cfg.gp_max_points),
            "gp": None if X is None else ("fitc" if dataset.uses_sparse_gp(cfg, X.shape[0]) else "full"),
            **state.learn_times, "wall_s": time.perf_counter() - setup.wall0,
            **({"model_effects": [discovery.describe(e) for e in state.effects]} if setup.discover else {})}


def write_rollout(setup: Setup, n: int, traj, state: LoopState, row: dict, rng, x_pred, x_pred_cov) -> None:
    """rollouts/rollout_NN.npz, atomically: the commit point of rollout n (with its metrics row
    and the generator state after it, for resuming), then its metrics.jsonl row."""
    empty, nom, pred = np.zeros((0,)), setup.nominal, state.prediction
    residual_pred = setup.method.residual and pred is not None
    meta = {"row": row, "rng_state": rng.bit_generator.state, "simulation_time_s": setup.simulation_time}
    setup.rundir.write_npz(
        f"rollouts/rollout_{n:02d}.npz", t=traj.t, x_true=traj.x_true, x_meas=traj.x_meas, u=traj.u,
        qpos=traj.qpos, xa=empty if nom is None else nom.xa, ua=empty if nom is None else nom.ua,
        pred_mean=pred.mean if residual_pred else empty, pred_cov=pred.cov if residual_pred else empty,
        pred_x_mean=empty if x_pred is None else x_pred, pred_x_cov=empty if x_pred_cov is None else x_pred_cov,
        state_names=np.array(setup.plant.state_names), status=traj.status, method=setup.method.name,
        meta=json.dumps(runs.jsonable(meta)))
    setup.rundir.append_metrics(row)


def real_rollout(setup: Setup, state: LoopState, n: int, rng) -> tuple[plants.Trajectory, dict]:
    """Line 4: apply pi^n to the real robot (its policy written first), and record it."""
    plant = setup.plant
    setup.rundir.write_npz(f"policies/policy_{n:02d}.npz", **state.params._asdict())   # before the rollout
    act = setup.first_policy if n == 1 else policy.controller(state.params, plant.task.u_max)
    traj = plants.rollout(plant, act, rng, noise=setup.cfg.noise)
    x_pred, x_pred_cov = predicted_states(setup, state.prediction)
    row = metrics_row(setup, state, n, traj, x_pred)
    write_rollout(setup, n, traj, state, row, rng, x_pred, x_pred_cov)
    if n == 1:
        src = "pi^a" if setup.method.uses_pia else "random controls"
    elif state.prediction is None:
        src = "pi^a re-planned on the corrected model"
    else:
        src = f"GP fit {row['gp_fit_s']:.1f} s, policy opt {row['policy_opt_s']:.1f} s"
    print(f"{setup.label} {n}: {'real ' if setup.label == 'rollout' else ''}cost {row['real_cost']:6.2f}  "
          f"success {'yes' if row['success'] else 'no '}  [{src}]"
          + ("" if traj.status == "ok" else f"  ({traj.status})"), flush=True)
    if traj.status != "ok":
        raise UserError(f"{plant.path}: the real plant's {traj.status} in rollout {n} "
                        f"(recorded in {setup.rundir.path}); check the MJCF's stiffness and timestep")
    return traj, row


def learn_from(setup: Setup, state: LoopState, traj: plants.Trajectory) -> LoopState:
    """Lines 5-10 after a real rollout: its data, the GP on all data so far, the improved
    policy and its prediction."""
    trajs = state.trajs + (traj,)
    X, Y = all_data(setup, trajs[state.gp_from:])                                     # line 5
    t = time.perf_counter()
    post, _ = dataset.fit_gp(X, Y, setup.cfg)                                         # line 6
    jax.block_until_ready(post)
    times = {"gp_fit_s": time.perf_counter() - t}
    t = time.perf_counter()
    params, prediction = setup.method.improve(setup, improve_start(setup, state), post,      # lines 7-10
                                              improve_key(setup.cfg, len(trajs)))
    jax.block_until_ready(prediction)
    times["policy_opt_s"] = time.perf_counter() - t
    return state._replace(params=params, prediction=prediction, X=X, Y=Y, learn_times=times, trajs=trajs,
                          learning_time=state.learning_time + times["gp_fit_s"] + times["policy_opt_s"])


def improve_key(cfg: Config, n: int):
    """The PRNG key of the improvement after real rollout n (its restarts' perturbations): a
    function of the seed and n only, so that a resumed run draws the same."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), IMPROVE_KEY), n)


def improve_start(setup: Setup, state: LoopState) -> PolicyParams:
    """The policy the improvement starts from: the one just run (``improve_from`` latest, the
    paper), or the one of the real rollout with the lowest cost so far (best; a rollout of random
    controls does not count), read back from policies/ so a resumed run starts from the same."""
    if setup.cfg.improve_from == "latest":
        return state.params
    costs = [(r["real_cost"], r["rollout"]) for r in state.rows if r["rollout"] > 1 or setup.method.uses_pia]
    if not costs:
        return state.params
    n = min(costs)[1]
    return state.params if n == len(state.rows) else runs.load_policy(setup.rundir.path, n)


def all_data(setup: Setup, trajs):
    """Line 5 over every rollout so far, against the current nominal: (X, Y), or (None, None)."""
    X = Y = None
    for tr in trajs:
        X, Y = dataset.append(X, Y, setup.method.data(tr, setup.nominal))
    return X, Y


# --- discovery: diagnose a failed rollout, correct f^a, re-plan pi^a ----------------------------

def after_rollout(setup: Setup, state: LoopState, traj: plants.Trajectory, n: int):
    """After failed rollout n: discovery (if on), and unless it changed the model, lines 5-10."""
    changed = False
    if setup.discover:
        setup, state, changed = discover_after(setup, state, traj, n)
    return setup, state if changed else learn_from(setup, state, traj)


def discover_after(setup: Setup, state: LoopState, traj: plants.Trajectory, n: int):
    """After failed rollout n: diagnose every real rollout so far against the current approximate
    model (:func:`pirem.discovery.discover`). If effects are accepted, correct the model and
    re-plan pi^a on it (:func:`apply_finding`); the finding is written before the next rollout,
    the re-planned pi^a with it. Returns (setup, state, whether the model changed)."""
    plant = setup.plant
    trajs = state.trajs + (traj,)
    found = discovery.discover(Problem.for_plant(plant), trajs, setup.cfg.seed)
    print(f"  discovery after rollout {n} ({found.seconds:.1f} s): "
          + (found.error or "; ".join(discovery.describe(e) for e in found.accepted) or "no effect the data carries"),
          flush=True)
    state = state._replace(discovery_time=state.discovery_time + found.seconds,
                           learning_time=state.learning_time + found.seconds)
    record = found.as_json()
    if not found.accepted:
        setup.rundir.write_json(f"discovery/after_{n:02d}.json", record)
        return setup, state, False
    t = time.perf_counter()
    setup, state, model_success = apply_finding(setup, state, record, n)
    record["replan_s"] = time.perf_counter() - t
    record["replan_model_success_rate"] = model_success
    setup.rundir.write_npz(f"policies/pia_{n:02d}.npz", **state.params._asdict())
    setup.rundir.write_json(f"discovery/after_{n:02d}.json", record)
    spread = "" if setup.cfg.replan_param_spread <= 0 else ", the effects drawn from their intervals"
    rate = "" if model_success is None else \
        f"; it succeeds in {100 * model_success:.0f} % of {setup.cfg.replan_success_draws} simulated rollouts{spread}"
    print(f"  pi^a re-planned on '{setup.plant.approx.name}' in {record['replan_s']:.1f} s{rate}", flush=True)
    return setup, state._replace(trajs=trajs, replan_time=state.replan_time + record["replan_s"]), True


def apply_finding(setup: Setup, state: LoopState, found: dict, n: int, replanned: PolicyParams | None = None):
    """The approximate model plus the effects ``found`` accepted after rollout n, pi^a re-planned on
    it (or ``replanned``, when resuming), its nominal, and the data re-expressed against it.
    Returns (setup, state, the re-planned pi^a's success rate on the corrected model, or None
    when it was not measured: resumed, or a derived model)."""
    plant = corrected_plant(setup.plant, found["accepted"], n)
    sim = system.for_plant(plant, setup.cfg.approx_max_substep_s)
    params, model_success = replanned, None
    if params is None and sim.differentiable:
        params, model_success = replan(setup.plant, plant, sim, found["accepted"], setup.cfg, setup.task,
                                       jax.random.fold_in(jax.random.PRNGKey(setup.cfg.seed), 1000 + n))
    elif params is None:
        params = pilco_in_simulation(plant, setup.cfg, setup.rundir.path, f"pia_search_after{n:02d}",
                                     start=state.params)
    nominal = sim.nominal(params, setup.task.start, plant.horizon, setup.task.u_max)
    setup = setup._replace(plant=plant, sim=sim, nominal=nominal)
    effects = state.effects + tuple({**e, "after_rollout": n} for e in found["accepted"])
    gp_from = state.gp_from if setup.cfg.replan_keep_data else n
    X, Y = all_data(setup, state.trajs[gp_from:])
    return setup, state._replace(params=params, prediction=None, X=X, Y=Y, effects=effects, gp_from=gp_from,
                                 learn_times={"gp_fit_s": 0.0, "policy_opt_s": 0.0}), model_success


def replan(before: plants.Plant, corrected: plants.Plant, sim, accepted: list[dict], cfg: Config,
           task: learn.TaskArrays, key) -> Found:
    """pi^a re-planned on ``sim``, the differentiable model of ``corrected`` (the plant ``before``
    plus the effects ``accepted``): :func:`initial_policy` with :func:`replan_search` on
    :func:`search_model`, and the point estimate ``sim`` as its fallback where the two differ."""
    searched = search_model(before, sim, accepted, cfg)
    return initial_policy(corrected, cfg, searched, task, key, replan_search(cfg),
                          fallback=sim if searched is not sim else None)


def search_model(before: plants.Plant, sim, accepted: list[dict], cfg: Config):
    """The model the re-planning search runs on: ``sim`` (the plant ``before`` corrected by
    ``accepted``) with the accepted force effects' coefficients drawn from their intervals
    (``cfg.replan_param_spread``; :mod:`pirem.uncertain`), or ``sim`` itself."""
    if cfg.replan_param_spread <= 0 or before.derived is not None:
        return sim
    return uncertain.uncertain(sim, before.approx, accepted, cfg.replan_param_spread)


def corrected_plant(plant: plants.Plant, accepted: list[dict], n: int) -> plants.Plant:
    """The plant with its approximate model plus the effects (report.json entries) accepted after
    rollout n (:func:`with_effects`)."""
    effs = [from_params(e["effect"], e["joint"], e["params"], e.get("actuator")) for e in accepted]
    return with_effects(plant, effs, f"after{n:02d}", f"corrected after rollout {n}")


def with_effects(plant: plants.Plant, effs, tag: str, why: str) -> plants.Plant:
    """The plant with the effects in its approximate model: forces in the analytic model's
    equations and its constants changed, or everything in the derived MjModel's arrays."""
    if plant.derived is not None:
        return dataclasses.replace(plant, derived=corrected_mjmodel(plant.derived, effs),
                                   derived_marks=f"{plant.derived_marks} ({why})")
    forces = [e for e in effs if e.kind != "parameter"]
    return dataclasses.replace(plant, approx=corrected_model(plant.approx, forces, tag),
                               approx_params=with_constants(plant.approx_params, effs))


def planned_model(plant: plants.Plant, run_dir: str, k: int) -> plants.Plant:
    """The plant with the approximate model rollout k's policy was planned on: f^a plus the effects
    discovery accepted after rollouts 1 .. k-1 of the run in ``run_dir`` (for videos' ghosts)."""
    for n in range(1, k):
        found = runs.load_discovery(run_dir, n)
        if found and found["accepted"]:
            plant = corrected_plant(plant, found["accepted"], n)
    return plant


# --- the run directory: open, resume, finish ----------------------------------------------------

def open_rundir(plant, cfg: Config, method: Method, out, resume) -> tuple[runs.RunDir, list]:
    """A new run directory with its config.json, or the one to resume and its completed rollouts."""
    if resume is not None:
        rundir, done = runs.RunDir(resume), runs.completed_rollouts(resume)
        rundir.rewrite_metrics([d["row"] for d in done])
        return rundir, done
    rundir = runs.RunDir.create(out, plant.name, method.name, cfg.seed)
    rundir.write_json("config.json", {
        "plant": plant.path, "plant_abspath": os.path.abspath(plant.path), "cwd": os.getcwd(),
        "approx_model": plant.approx.name, "derived_marks": plant.derived_marks, "method": method.name,
        "config": dataclasses.asdict(cfg),
        "task": plant.task._asdict(), "approx_params": plant.approx_params, "sim_dt": plant.sim_dt,
        "n_substeps": plant.n_substeps, "horizon_steps": plant.horizon, "code_version": runs.code_version(),
        "argv": sys.argv})
    return rundir, []


def restore(setup: Setup, params: PolicyParams, done: list, rng):
    """The loop state after the last completed rollout of a killed run (the data of every one
    before it, the policy it ran, the generator state after it), and that rollout's trajectory
    if learning from it is still to do (redone: every step is deterministic given the seed)."""
    rows = tuple(d["row"] for d in done)
    if len(done) > 1:
        params = runs.load_policy(setup.rundir.path, len(done))
    rng.bit_generator.state = done[-1]["rng_state"]
    learning = sum(r.get("gp_fit_s", 0.0) + r.get("policy_opt_s", 0.0) for r in rows[1:])
    solved = bool(rows[-1]["success"])
    print(f"resuming {setup.rundir.path}: {len(done)} real rollout(s) completed"
          + ("; the last one solved the task" if solved else ""), flush=True)
    state = LoopState(params, None, None, None, {"gp_fit_s": 0.0, "policy_opt_s": 0.0}, learning, rows, solved,
                      tuple(d["traj"] for d in done[:-1]))
    for k in range(1, len(done)):          # what discovery found after rollouts 1 .. last - 1
        found = runs.load_discovery(setup.rundir.path, k)
        if found is None:
            continue
        state = state._replace(discovery_time=state.discovery_time + found["seconds"],
                               learning_time=state.learning_time + found["seconds"],
                               replan_time=state.replan_time + found.get("replan_s", 0.0))
        if found["accepted"]:
            setup, state, _ = apply_finding(setup, state, found, k, replanned=runs.load_pia(setup.rundir.path, k))
    X, Y = all_data(setup, state.trajs[state.gp_from:])
    state = state._replace(params=params, X=X, Y=Y)   # params: the policy the last completed rollout ran
    redo = not solved and len(done) < setup.cfg.max_rollouts
    return setup, state, done[-1]["traj"] if redo else None


def evaluate(plant: plants.Plant, params, cfg: Config, rng) -> list[bool]:
    """Success of ``cfg.eval_rollouts`` rollouts from start + N(0, eval_start_std^2 I)
    (not counted as experience)."""
    act = policy.controller(params, plant.task.u_max)
    out = []
    for _ in range(cfg.eval_rollouts):
        x0 = plant.task.start + cfg.eval_start_std * rng.standard_normal(len(plant.task.start))
        out.append(plants.succeeded(plant, plants.rollout(plant, act, rng, x0=x0, noise=cfg.noise)))
    return out


def finish(setup: Setup, state: LoopState, rng, plots: bool, resumed: bool, extended: dict | None) -> dict:
    """After the last rollout: the evaluation, the final policy, the plots, summary.json (last)."""
    plant, cfg, rows = setup.plant, setup.cfg, state.rows
    evals = evaluate(plant, state.params, cfg, rng) if state.solved else []
    summary = {
        "solved": state.solved, "rollouts": len(rows), "real_experience_s": len(rows) * plant.task.horizon_s,
        "simulation_time_s": setup.simulation_time + state.replan_time, "learning_time_s": state.learning_time,
        "wall_time_s": time.perf_counter() - setup.wall0, "method": setup.method.name, "plant": plant.path,
        "seed": cfg.seed, "eval_success_rate": float(np.mean(evals)) if evals else None,
        "final_real_cost": rows[-1]["real_cost"], "max_rollouts": cfg.max_rollouts, "resumed": resumed,
    }
    if setup.discover:
        summary |= {"discovered_effects": list(state.effects), "discovery_time_s": state.discovery_time,
                    "replan_time_s": state.replan_time}
    if extended is not None:
        summary["extended_from_max_rollouts"] = extended["max_rollouts"]
    setup.rundir.write_npz("policies/final.npz", **state.params._asdict())
    if plots:
        plotting.run_plots(setup.rundir.path)
    summary["wall_time_s"] = time.perf_counter() - setup.wall0
    setup.rundir.write_json("summary.json", summary)
    return summary | {"run_dir": setup.rundir.path}


# --- Algorithm 1 ------------------------------------------------------------------------------

def run(plant: plants.Plant, cfg: Config, out: str | None, plots: bool = True, method: str = "pirem",
        resume: str | None = None, label: str = "rollout", extended: dict | None = None,
        pia: PolicyParams | None = None) -> dict:
    """Algorithm 1 with ``method`` ('pirem', 'pilco' or 'pilco+pia'), into the run directory
    ``out`` (or continuing the killed run ``resume``). Returns summary.json's contents.

    Crash safety: the policy of rollout n is written before the rollout, and the rollout (with
    the generator state after it and its metrics row) atomically after it; ``summary.json`` is
    written last, so a killed run is never mistaken for a finished one. ``extended``: the
    summary of a finished run that stopped unsolved at a smaller max_rollouts and is continued
    to ``cfg.max_rollouts`` (its wall time is carried over). ``pia``: pi^a given, not searched
    for (a method that uses pi^a)."""
    m = get_method(method)
    wall0 = time.perf_counter()
    rundir, done = open_rundir(plant, cfg, m, out, resume)
    rng = np.random.default_rng(cfg.seed)
    setup, params = prepare(plant, cfg, m, rundir, done, label, pia)                  # lines 1-2
    # a resumed run's wall time goes on from its last completed rollout's (an extended run's, from
    # its summary's): the work a kill lost is not counted, the work redone is
    carried = extended["wall_time_s"] if extended else (done[-1]["row"].get("wall_s", 0.0) if done else 0.0)
    setup = setup._replace(wall0=wall0 - carried)
    no_time = {"gp_fit_s": 0.0, "policy_opt_s": 0.0}
    state, redo = LoopState(params, None, None, None, no_time, 0.0, (), False), None
    if done:
        setup, state, redo = restore(setup, params, done, rng)
    if redo is not None:
        setup, state = after_rollout(setup, state, redo, len(done))
    for n in range(len(state.rows) + 1, cfg.max_rollouts + 1):                        # line 3
        if state.solved:
            break
        traj, row = real_rollout(setup, state, n, rng)                                # line 4
        state = state._replace(rows=state.rows + (row,), solved=bool(row["success"]))
        if state.solved or n == cfg.max_rollouts:
            break
        setup, state = after_rollout(setup, state, traj, n)                          # lines 5-10
    return finish(setup, state, rng, plots, resume is not None, extended)
