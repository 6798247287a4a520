"""Algorithm 1 of the paper as named phases over a loop state.

    1: learn pi^a on the approximate model            -> prepare (pirem.search.find_pia)
    2: targets Delta x_g,t = x_g - x^a_t; pi^1 = pi^a  -> prepare (the nominal trajectory)
    3: while the task is not learned:                 -> run
    4:     apply pi^n to the real robot                -> real_rollout
    5:     X^d = X^r - X^a                             -> Method.data
    6:     learn the residual GP (eq. 7)               -> learn_from (dataset.fit_gp)
    7-10:  improve pi by gradients on eqs. (11)-(12)   -> learn_from (improve, Method.model)

With discovery (``Config.discover``, on by default for PI-REM), a failed rollout is first
diagnosed (:func:`pirem.replan.discover_after`): if the data carries effects the approximate
model lacks, they are added to it (f^a + effects), pi^a is re-planned on the corrected model
(lines 1-2 again), every earlier rollout's data is re-expressed against the new nominal, and
the next rollout is the new pi^a's; otherwise lines 5-10 run as usual.

A :class:`Method` is chosen once: PI-REM, or the baselines PILCO (a GP of the full dynamics,
first rollout with random controls) and PILCO+pi^a (the same, first rollout with pi^a). They
run through the same loop, optimizer, policy, cost, GP and stopping rule, so that only the
model of the real system differs. The state between rollouts is a :class:`LoopState`;
resuming a killed run restores one from the run directory (:func:`restore`).
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from pirem import (
    config,
    dataset,
    learn,
    plant as plants,
    plots as plotting,
    policy,
    profile,
    real as reals,
    runs,
    search,
    system,
)
from pirem.config import Config
from pirem.errors import UserError
from pirem.experience import evaluate, real_rollout
from pirem.pages import run as run_page
from pirem.replan import apply_finding, discover_after
from pirem.state import LoopState, Method, Setup, all_data, with_prior_mean
from pirem.types import Gaussian, PolicyParams

IMPROVE_KEY = 0x1A9B0  # the policy improvement's restarts (improve_key)


# --- the methods ----------------------------------------------------------------------------

def residual_model(setup: Setup, post) -> learn.Residual:
    """PI-REM's prediction (eqs. 11-12): the residual GP around pi^a's nominal trajectory."""
    return learn.Residual(post, setup.nominal, setup.start)


def dynamics_model(setup: Setup, post) -> learn.Dynamics:
    """PILCO's prediction: the GP of the full dynamics from the start state."""
    return learn.Dynamics(post, setup.start, setup.plant.horizon)


METHODS = {
    "pirem": Method("pirem", True, True, dataset.residual_data, residual_model),
    "pilco": Method("pilco", False, False, dataset.dynamics_data, dynamics_model),
    "pilco+pia": Method("pilco+pia", True, False, dataset.dynamics_data, dynamics_model),
}


def get_method(name: str) -> Method:
    if name not in METHODS:
        raise UserError(f"--method {name}: unknown method; valid: {', '.join(METHODS)}")
    return METHODS[name]


# --- lines 1-2: pi^a and the nominal trajectory -------------------------------------------------

def prepare(plant, cfg, method: Method, rundir: runs.RunDir, done, label: str,
            pia: PolicyParams | None = None, real=(None, "mjcf")) -> tuple[Setup, PolicyParams]:
    """Lines 1-2 (for the methods that use pi^a): pi^a (``pia`` when given, else found), its
    nominal trajectory, the first controller. Returns the run's :class:`Setup` and the policy
    the search starts from. ``real``: (the real system, its --real spec)."""
    sim, task = system.for_plant(plant, cfg.approx_max_substep_s, cfg.derived), search.task_arrays(plant)
    noise_cov = search.start_covariance(plant)
    d = len(plant.state_names)
    restarts = None
    if method.uses_pia:
        t = time.perf_counter()
        with profile.phase("pi^a"):
            found = search.find_pia(plant, cfg, sim, task, rundir.path, run) if pia is None else search.Found(pia, None)
        params, restarts = found.params, found.restarts
        nominal = with_prior_mean(cfg, method, sim, sim.nominal(params, task.start, plant.horizon, task.u_max))
        simulation_time = done[0].get("simulation_time_s", 0.0) if done else time.perf_counter() - t
        if not done and pia is None:
            print(search.pia_verdict(plant, nominal, simulation_time), flush=True)
        first = policy.controller(params, plant.task.u_max)
    else:
        params = policy.init_params(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 1), task.start,
                                    search.policy_spread(plant, task), cfg.n_basis, plant.task.n_u)
        nominal, simulation_time = None, 0.0
        first = random_policy(np.random.default_rng([cfg.seed, 1]), plant.task.u_max)
    start = Gaussian(jnp.zeros(d), noise_cov) if method.residual else Gaussian(task.start, noise_cov)
    setup = Setup(plant, cfg, method, rundir, sim, task, nominal, start, first, simulation_time, label,
                  discovers(cfg, method), runner=run, real=real[0], real_spec=real[1], pia_restarts=restarts)
    return setup, params


def discovers(cfg: Config, method: Method) -> bool:
    """Whether this run diagnoses its failed rollouts: ``cfg.discover`` (auto: PI-REM only), for
    a method that starts from pi^a (analytic or derived approximate model alike)."""
    want = cfg.discover == "on" or (cfg.discover == "auto" and method.name == "pirem")
    if want and not method.uses_pia:
        raise UserError(f"--discover with --method {method.name}: discovery re-plans pi^a, which this "
                        f"method does not use; use pirem or pilco+pia")
    return want


def random_policy(rng: np.random.Generator, u_max: np.ndarray):
    """PILCO's first rollout: controls drawn uniformly from [-u_max, u_max] (each actuator's) each step."""
    return lambda x: rng.uniform(-u_max, u_max)


# --- lines 5-10: learning from it ---------------------------------------------------------------

def after_rollout(setup: Setup, state: LoopState, traj: plants.Trajectory, n: int):
    """After failed rollout n: discovery (if on), and unless it changed the model, lines 5-10."""
    changed = False
    if setup.discover:
        setup, state, changed = discover_after(setup, state, traj, n)
    return setup, state if changed else learn_from(setup, state, traj)


def learn_from(setup: Setup, state: LoopState, traj: plants.Trajectory) -> LoopState:
    """Lines 5-10 after a real rollout: its data, the GP on all data so far, the improved
    policy and its prediction."""
    trajs = state.trajs + (traj,)
    X, Y = all_data(setup, trajs[state.gp_from:])                                     # line 5
    t = time.perf_counter()
    with profile.phase("GP fit"):
        post, _ = dataset.fit_gp(X, Y, setup.cfg.gp)                                  # line 6
        jax.block_until_ready(post)
    times = {"gp_fit_s": time.perf_counter() - t}
    t = time.perf_counter()
    with profile.phase("policy improvement"):
        params, prediction = improve(setup, improve_start(setup, state), post,              # lines 7-10
                                     improve_key(setup.cfg, len(trajs)))
        jax.block_until_ready(prediction)
    times["policy_opt_s"] = time.perf_counter() - t
    return state._replace(params=params, prediction=prediction, X=X, Y=Y, learn_times=times, trajs=trajs,
                          learning_time=state.learning_time + times["gp_fit_s"] + times["policy_opt_s"])


def improve(setup: Setup, params: PolicyParams, post, key):
    """Lines 7-10: the policy improved by gradients on the expected return of the method's
    prediction (``cfg.improve``, :func:`pirem.learn.improve`), from ``params``, and that
    prediction under it."""
    c, model = setup.cfg.improve, setup.method.model(setup, post)
    params, _ = learn.improve(params, model, setup.task, iters=c.iters, lr=c.lr, progress=setup.cfg.progress,
                              saturated_schedule=setup.cfg.width_schedule, restarts=c.restarts, key=key,
                              restart_spread=c.restart_spread)
    return params, model.predict(params, setup.task)


def improve_key(cfg: Config, n: int):
    """The PRNG key of the improvement after real rollout n (its restarts' perturbations): a
    function of the seed and n only, so that a resumed run draws the same."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), IMPROVE_KEY), n)


def improve_start(setup: Setup, state: LoopState) -> PolicyParams:
    """The policy the improvement starts from: the one just run (``improve.start`` latest, the
    paper), or the one of the real rollout with the lowest cost so far (best; a rollout of random
    controls does not count), read back from policies/ so a resumed run starts from the same."""
    if setup.cfg.improve.start == "latest":
        return state.params
    costs = [(r["real_cost"], r["rollout"]) for r in state.rows if r["rollout"] > 1 or setup.method.uses_pia]
    if not costs:
        return state.params
    n = min(costs)[1]
    return state.params if n == len(state.rows) else runs.load_policy(setup.rundir.path, n)


# --- the run: open, resume, finish --------------------------------------------------------------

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


def finish(setup: Setup, state: LoopState, rng, plots: bool, resumed: bool, extended: dict | None) -> dict:
    """After the last rollout: the evaluation, the final policy, the plots, summary.json (last)."""
    plant, cfg, rows = setup.plant, setup.cfg, state.rows
    with profile.phase("evaluation"):
        evals = evaluate(setup, state.params, cfg, rng) if state.solved else []
    summary = {
        "solved": state.solved, "rollouts": len(rows), "real_experience_s": len(rows) * plant.task.horizon_s,
        "simulation_time_s": setup.simulation_time + state.replan_time, "learning_time_s": state.learning_time,
        "wall_time_s": time.perf_counter() - setup.wall0, "method": setup.method.name, "plant": plant.path,
        "real": setup.real_spec,
        "seed": cfg.seed, "eval_success_rate": float(np.mean(evals)) if evals else None,
        "final_real_cost": rows[-1]["real_cost"], "max_rollouts": cfg.max_rollouts, "resumed": resumed,
    }
    if setup.discover:
        summary |= {"discovered_effects": [a.as_json() for a in state.effects],
                    "discovery_time_s": state.discovery_time, "replan_time_s": state.replan_time}
    if extended is not None:
        summary["extended_from_max_rollouts"] = extended["max_rollouts"]
    setup.rundir.write_npz(runs.FINAL_POLICY, **state.params._asdict())
    if plots:
        with profile.phase("plots"):
            plotting.run_plots(setup.rundir.path)
    summary["wall_time_s"] = time.perf_counter() - setup.wall0
    summary["profile_s"] = profile.seconds()   # this process's phases (a resumed run: since the resume)
    setup.rundir.write_json(runs.SUMMARY, summary)
    try:
        run_page.write(setup.rundir.path)
    except (OSError, UserError, ValueError, KeyError) as err:   # the run is complete without its page
        print(f"note: the run's page was not written ({err}); python -m pirem.report {setup.rundir.path} writes it")
    return summary | {"run_dir": setup.rundir.path}


# --- Algorithm 1 ------------------------------------------------------------------------------

def run(plant: plants.Plant, cfg: Config, out: str | None, plots: bool = True, method: str = "pirem",
        resume: str | None = None, label: str = "rollout", extended: dict | None = None,
        pia: PolicyParams | None = None, real: str | None = None) -> dict:
    """Algorithm 1 with ``method`` ('pirem', 'pilco' or 'pilco+pia') on the real system ``real``
    (:mod:`pirem.real`; default: the plant's MJCF), into the run directory ``out`` (or
    continuing the killed run ``resume``). Returns summary.json's contents.

    Crash safety: the policy of rollout n is written before the rollout, and the rollout (with
    the generator state after it and its metrics row) atomically after it; ``summary.json`` is
    written last, so a killed run is never mistaken for a finished one. ``extended``: the
    summary of a finished run that stopped unsolved at a smaller max_rollouts and is continued
    to ``cfg.max_rollouts`` (its wall time is carried over). ``pia``: pi^a given, not searched
    for (a method that uses pi^a)."""
    m = get_method(method)
    wall0 = time.perf_counter()
    if m.residual and cfg.gp.prior_mean == "linearized" and not system.for_plant(plant, cfg.approx_max_substep_s,
                                                                            cfg.derived).differentiable:
        raise UserError(f"--set gp.prior_mean={cfg.gp.prior_mean}: {plant.path}'s approximate model is simulated by "
                        f"MuJoCo, which gives no linearisation; use --set derived=jax (its differentiable copy, where "
                        f"the file allows it: pirem.approx.rigid.unsupported) or gp.prior_mean=auto")
    spec = reals.spec_for(plant, real)
    the_real = reals.open_system(plant, spec, cfg.seed)    # before the run directory: bad input writes nothing
    try:
        record = runs.config_record(plant, config.as_dict(cfg), m.name, spec)
        rundir, done = runs.open_run(out, resume, plant.name, m.name, record)
        rng = np.random.default_rng(cfg.seed)
        setup, params = prepare(plant, cfg, m, rundir, done, label, pia, (the_real, spec))    # lines 1-2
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
        for n in range(len(state.rows) + 1, cfg.max_rollouts + 1):                    # line 3
            if state.solved:
                break
            traj, row = real_rollout(setup, state, n, rng)                            # line 4
            state = state._replace(rows=state.rows + (row,), solved=bool(row["success"]))
            if state.solved or n == cfg.max_rollouts:
                break
            setup, state = after_rollout(setup, state, traj, n)                      # lines 5-10
        return finish(setup, state, rng, plots, resume is not None, extended)
    finally:
        reals.close(the_real)
