"""``python -m pirem.train PLANT.xml``: PI-REM, Algorithm 1 of the paper.

    1: learn pi^a on the approximate model            -> learn.find_initial_policy
    2: targets Delta x_g,t = x_g - x^a_t; pi^1 = pi^a  -> learn.nominal_trajectory
    3: while the task is not learned:
    4:     apply pi^n to the real robot                -> plant.rollout
    5:     X^d = X^r - X^a                             -> residual_data
    6:     learn the residual GP (eq. 7)               -> learn.fit_model
    7-10:  improve pi by gradients on eqs. (11)-(12)   -> learn.improve_policy
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from pirem import gp, learn, plant as plants, policy, runs
from pirem.config import Config, from_dict as config_from_dict, with_overrides
from pirem.cost import saturating_cost
from pirem.errors import UserError, exits_cleanly
from pirem.predict import Nominal, dynamics_gp_input, propagate, propagate_state, residual_gp_input
from pirem.types import Gaussian


METHODS = ("pirem", "pilco", "pilco+pia")


def residual_data(traj: plants.Trajectory, nominal: Nominal):
    """GP training set of eq. (7) from one real rollout: inputs (x^a_t, u^a_t, Delta_t),
    targets Delta x_{t+1} - Delta x_t, t = 0..n-1 (n = steps completed)."""
    n = traj.u.shape[0]
    xa, ua = np.asarray(nominal.xa), np.asarray(nominal.ua)
    dx = traj.x_meas - xa[: n + 1]
    du = traj.u - ua[:n]
    X = np.asarray(residual_gp_input(xa[:n], ua[:n], dx[:n], du))
    return X, dx[1:] - dx[:-1]


def dynamics_data(traj: plants.Trajectory):
    """PILCO's training set from one real rollout: inputs (x_t, u_t), targets
    x_{t+1} - x_t, t = 0..n-1, on the measured (noisy) states."""
    n = traj.u.shape[0]
    X = np.asarray(dynamics_gp_input(traj.x_meas[:n], traj.u))
    return X, traj.x_meas[1:n + 1] - traj.x_meas[:n]


def gp_subset(X, Y, max_points: int):
    """All the data, or ``max_points`` of it evenly spaced over every rollout so far.

    The moment-matched prediction costs O(E^2 n^2 D) per step (exp-bound: ~5 ns per
    element of each n x n matrix on this CPU), so past ~128 points it dominates a run.
    These points are the sparse GP's inducing inputs (``gp_sparse``, the default) or,
    without it, the only data the GP sees. The same rule applies to every method."""
    n = len(X)
    if n <= max_points:
        return X, Y
    idx = np.unique(np.round(np.linspace(0, n - 1, max_points)).astype(int))
    return X[idx], Y[idx]


def uses_sparse_gp(cfg: Config, n_points: int) -> bool:
    """Past gp_max_points (and with gp_sparse), the GP is FITC over all the data."""
    return cfg.gp_sparse and n_points > cfg.gp_max_points


def fit_gp(X, Y, cfg: Config):
    """Algorithm 1, line 6: the GP on every rollout's data so far, (posterior, hyperparameters).
    Evidence maximisation on at most ``gp_max_points`` (:func:`gp_subset`); past them (with
    ``gp_sparse``) FITC over all the data, the subset as inducing inputs and its hyperparameters,
    so the prediction keeps the subset's size (no recompilation)."""
    X_fit, Y_fit = gp_subset(X, Y, cfg.gp_max_points)
    data = gp.make_data(X_fit, Y_fit, gp.capacity_for(len(X_fit), cfg.gp_min_capacity))
    post, hyper, _ = learn.fit_model(data, cfg.gp_steps)
    if uses_sparse_gp(cfg, len(X)):
        every = gp.make_data(X, Y, gp.capacity_for(len(X), cfg.gp_min_capacity))
        post = gp.sparse_posterior(every, data, hyper)
    return post, hyper


def random_policy(rng: np.random.Generator, u_max: float):
    """PILCO's first rollout: controls drawn uniformly from [-u_max, u_max] each step."""
    return lambda x: float(rng.uniform(-u_max, u_max))


def predicted_states(method: str, prediction, nominal):
    """The real-state prediction (mean (N+1, d), cov) for the coming rollout, or None.
    PI-REM: x^a + Delta x (before any data, the approximate model itself, x^a);
    PILCO: the state prediction of the dynamics GP (none before the first data)."""
    if method == "pirem":
        if prediction is None:
            return np.asarray(nominal.xa), None
        return np.asarray(nominal.xa) + np.asarray(prediction.mean), np.asarray(prediction.cov)
    if prediction is None:
        return None, None
    return np.asarray(prediction.mean), np.asarray(prediction.cov)


def check_method(method: str) -> None:
    if method not in METHODS:
        raise UserError(f"--method {method}: unknown method; valid: {', '.join(METHODS)}")


def real_cost(plant: plants.Plant, traj: plants.Trajectory) -> float:
    """sum_t c(x_t) of eq. (1) on the true states of a real rollout."""
    c = jax.vmap(saturating_cost, in_axes=(0, None, None))(
        jnp.asarray(traj.x_true), jnp.asarray(plant.task.goal), jnp.asarray(plant.task.cost_width))
    return float(jnp.sum(c))


def policy_fn(params, u_max):
    pi = policy.as_posterior(params)
    act = jax.jit(lambda x: policy.action(pi, x, u_max))
    return lambda x: float(act(jnp.asarray(x)))


def _rms(a, b):
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def approx_problem(plant: plants.Plant, cfg: Config):
    """The discretised approximate model and the task as arrays."""
    task = plant.task
    n_sub = max(1, int(np.ceil(task.ctrl_dt / cfg.approx_max_substep_s - 1e-9)))
    # a derived ('mjcf') model is simulated by MuJoCo (pirem.derived), not integrated here
    sim = None if plant.derived is not None else learn.ApproxSim(plant.approx, plant.approx_params,
                                                                   task.ctrl_dt, n_sub)
    jtask = learn.Task(jnp.asarray(task.start), jnp.asarray(task.goal),
                       jnp.asarray(task.cost_width), jnp.asarray(task.u_max))
    return sim, jtask


def policy_spread(plant: plants.Plant, jtask):
    """Initial RBF center spread: the start-goal distance (>= 1) in positions, >= 4 in velocities."""
    spread = jnp.maximum(jnp.abs(jtask.goal - jtask.start), 1.0)
    return jnp.where(jnp.array(plant.approx.is_velocity), jnp.maximum(spread, 4.0), spread)


def initial_policy(plant: plants.Plant, cfg: Config, sim, jtask, key):
    """Algorithm 1, line 1: pi^a by gradient descent on the approximate model.
    Random centers spread over the start-goal distance (>= 1) in positions and
    >= 4 in velocities. pi^a is meant to solve the approximate task: when the
    best of a batch of restarts does not (the success rule applied to its
    trajectory on the approximate model), a fresh batch is tried, up to
    ``cfg.pia_attempts`` batches; the best policy seen is returned either way."""
    spread = policy_spread(plant, jtask)
    if plant.task.pia_bounds:     # pirem.pia_bounds: the search only, not the task's own cost
        bound = [plant.task.pia_bounds.get(s, np.inf) for s in plant.state_names]
        jtask = jtask._replace(bound=jnp.asarray(bound, dtype=jnp.float64))
    best, best_value = None, np.inf
    for attempt in range(cfg.pia_attempts):
        k = key if attempt == 0 else jax.random.fold_in(key, attempt)
        pia, values = learn.find_initial_policy(
            sim, jtask, plant.horizon, k, n_basis=cfg.n_basis, restarts=cfg.pia_restarts,
            iters=cfg.pia_iters, lr=cfg.pia_lr, n_starts=cfg.pia_starts, start_std=cfg.pia_start_std,
            spread=spread, progress=cfg.progress)
        if float(np.min(values)) < best_value:
            best, best_value = pia, float(np.min(values))
        nominal = learn.nominal_trajectory(sim, best, jtask, plant.horizon)
        if solves_approximate_task(plant, nominal):
            break
        if attempt + 1 < cfg.pia_attempts:
            print(f"pi^a batch {attempt + 1} does not solve the approximate task; trying "
                  f"{cfg.pia_restarts} more restarts", flush=True)
    return best


def simulated_plant(plant: plants.Plant) -> plants.Plant:
    """Route (b): the derived approximate model as a plant of its own (same task), so that
    any method can be run on it in simulation."""
    return dataclasses.replace(plant, model=plant.derived, derived=None, name=f"{plant.name}-derived")


def derived_initial_policy(plant: plants.Plant, cfg: Config, run_path: str):
    """Algorithm 1, line 1 for a derived ('mjcf') approximate model: PILCO on the simulated
    model (the seed's own route), at most ``cfg.pia_sim_rollouts`` simulated rollouts, in
    ``RUN_DIR/pia_search`` (a run directory of its own: metrics, rollouts, policies). A
    search a kill interrupted is resumed; one that finished is reused. Returns its final
    policy, which solves the derived task unless the search ran out of rollouts (then said)."""
    out = os.path.join(run_path, "pia_search")
    inner = dataclasses.replace(cfg, max_rollouts=cfg.pia_sim_rollouts, eval_rollouts=0)
    summary_file = os.path.join(out, "summary.json")
    if os.path.isfile(summary_file):
        with open(summary_file) as f:
            s = json.load(f)
    else:
        print(f"pi^a: PILCO on the derived model (the plant without {plant.derived_marks}), "
              f"at most {inner.max_rollouts} simulated rollouts, in {out}", flush=True)
        resume = out if os.path.isfile(os.path.join(out, "config.json")) else None
        s = run(simulated_plant(plant), inner, None if resume else out, plots=False, method="pilco",
                resume=resume, label="  pi^a search: simulated rollout")
    if not s["solved"]:
        print(f"pi^a: PILCO did not solve the derived model in {s['rollouts']} simulated rollouts; "
              f"using its last policy", flush=True)
    return runs.load_policy_file(os.path.join(out, "policies", "final.npz"))


def derived_nominal(plant: plants.Plant, params) -> Nominal:
    """Algorithm 1, line 2 for a derived model: pi^a simulated by MuJoCo on the derived model
    from the start state, without measurement noise: (x^a_t, u^a_t)."""
    traj = plants.rollout(plant, policy_fn(params, plant.task.u_max), np.random.default_rng(0),
                          noise=False, model=plant.derived)
    if traj.status != "ok":
        raise UserError(f"{plant.path}: pi^a's run on the derived model {traj.status}; check the "
                        f"MJCF's timestep and what pirem.unmodeled leaves out")
    return Nominal(jnp.asarray(traj.x_true), jnp.asarray(traj.u))


def solves_approximate_task(plant: plants.Plant, nominal: Nominal) -> bool:
    """The plant's success rule applied to pi^a's trajectory on the approximate model."""
    xa = np.asarray(nominal.xa)
    t = np.arange(len(xa)) * plant.task.ctrl_dt
    return plants.succeeded(plant, plants.Trajectory(t, xa, xa, np.asarray(nominal.ua), xa[:1], "ok"))


def parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m pirem.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("plant", nargs="?", help="MJCF plant with its task, e.g. models/pendulum_wall.xml")
    p.add_argument("--resume", metavar="RUN_DIR",
                   help="continue a killed run from its completed rollouts (its plant, method and "
                        "settings come from its config.json); with --max-rollouts N, also extend a "
                        "finished run that stopped unsolved at its max_rollouts to N rollouts")
    p.add_argument("--method", default="pirem", metavar="{" + ",".join(METHODS) + "}",
                   help="pirem (default), or the baselines pilco / pilco+pia (PILCO from random "
                        "controls / from pi^a)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-rollouts", type=int, default=None, help="real rollouts at most (pi^a's included)")
    p.add_argument("--out", default=None, help="run directory (default runs/<plant>-pirem-seed<N>-<time>)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a setting of pirem.config.Config, e.g. --set policy_iters=500")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--approx-effects", metavar="REPORT_JSON",
                   help="add the effects of a pirem.diagnose report.json to the approximate model "
                        "(pi^a and the nominal trajectory then come from the corrected model)")
    p.add_argument("--video", action="store_true",
                   help="render the final rollout to render/<run-name>/rollout_NN.mp4 at the end "
                        "(python -m pirem.render; the GL backend is checked before training)")
    return p.parse_args(argv)


def run(plant: plants.Plant, cfg: Config, out: str | None, plots: bool = True,
        method: str = "pirem", resume: str | None = None, label: str = "rollout",
        extended: dict | None = None) -> dict:
    """Algorithm 1 for ``method`` 'pirem'; the baselines 'pilco' (a GP of the full
    dynamics, first rollout with random controls) and 'pilco+pia' (the same, first
    rollout with pi^a) run through the same loop, optimizer, policy, cost, GP and
    stopping rule, so that only the model of the real system differs.

    Crash safety: the policy of rollout n is written before the rollout, and the
    rollout (with the generator state after it and its metrics row) atomically after
    it; ``summary.json`` is written last. ``resume`` (a run directory) continues a
    killed run from its completed rollouts: nothing completed is repeated, and since
    every step is deterministic given the seed, the result is the uninterrupted run's.
    ``extended``: the summary of a finished run that stopped unsolved at a smaller
    max_rollouts and is continued to ``cfg.max_rollouts`` (its wall time is carried over)."""
    check_method(method)
    wall0 = time.perf_counter()
    task = plant.task
    if resume is None:
        rundir = runs.RunDir.create(out, plant.name, method, cfg.seed)
        rundir.write_json("config.json", {
            "plant": plant.path, "plant_abspath": os.path.abspath(plant.path), "cwd": os.getcwd(),
            "approx_model": plant.approx.name, "method": method, "config": dataclasses.asdict(cfg), "task": task._asdict(), "approx_params": plant.approx_params,
            "sim_dt": plant.sim_dt, "n_substeps": plant.n_substeps, "horizon_steps": plant.horizon,
            "code_version": runs.code_version(), "argv": sys.argv,
        })
        done = []
    else:
        rundir = runs.RunDir(resume)
        done = runs.completed_rollouts(resume)
        rundir.rewrite_metrics([d["row"] for d in done])
    rng = np.random.default_rng(cfg.seed)
    sim, jtask = approx_problem(plant, cfg)
    d = len(plant.state_names)
    residual = method == "pirem"
    noise_cov = jnp.diag(jnp.asarray(task.noise_std) ** 2 + 1e-8)

    nominal, simulation_time = None, 0.0
    if method in ("pirem", "pilco+pia"):
        t = time.perf_counter()
        if done:
            # pi^a is the policy of the first rollout, on disk; its nominal is recomputed (deterministic).
            params = runs.load_policy(resume, 1)
            simulation_time = done[0]["simulation_time_s"]
        elif plant.derived is not None:
            # Line 1, route (b): PILCO on the derived MuJoCo model, as the paper found pi^a.
            params = derived_initial_policy(plant, cfg, rundir.path)
        else:
            # Line 1: pi^a on the approximate model ("simulation time").
            params = initial_policy(plant, cfg, sim, jtask, jax.random.PRNGKey(cfg.seed))
        # Line 2: the nominal trajectory fixes the targets Delta x_g,t = x_g - x^a_t.
        if plant.derived is not None:
            nominal = derived_nominal(plant, params)
        else:
            nominal = jax.block_until_ready(learn.nominal_trajectory(sim, params, jtask, plant.horizon))
        if not done:
            simulation_time = time.perf_counter() - t
            print(f"pi^a found on the approximate model '{plant.approx.name}' in {simulation_time:.1f} s")
        first_policy = policy_fn(params, task.u_max)
    else:
        # PILCO: random controls in the first rollout; the policy search starts from a random RBF policy.
        params = policy.init_params(jax.random.fold_in(jax.random.PRNGKey(cfg.seed), 1), jtask.start,
                                    policy_spread(plant, jtask), cfg.n_basis)
        first_policy = random_policy(np.random.default_rng([cfg.seed, 1]), task.u_max)

    start = Gaussian(jnp.zeros(d), noise_cov) if residual else Gaussian(jtask.start, noise_cov)
    state = {"prediction": None, "learn_times": {"gp_fit_s": 0.0, "policy_opt_s": 0.0},
             "X": None, "Y": None, "params": params, "learning_time": 0.0}

    def learn_from(traj):
        """Lines 5-10 after a real rollout: the data, the GP, the improved policy and its prediction."""
        # Line 5: X^d = X^r - X^a (PI-REM), or (x_t, u_t) -> x_{t+1} - x_t (PILCO).
        X, Y = residual_data(traj, nominal) if residual else dynamics_data(traj)
        state["X"] = X if state["X"] is None else np.concatenate([state["X"], X])
        state["Y"] = Y if state["Y"] is None else np.concatenate([state["Y"], Y])
        # Line 6: the GP model.
        t = time.perf_counter()
        post, _ = fit_gp(state["X"], state["Y"], cfg)
        jax.block_until_ready(post)
        times = {"gp_fit_s": time.perf_counter() - t}
        # Lines 7-10: policy improvement on the learned model.
        t = time.perf_counter()
        p = state["params"]
        if residual:
            p, _ = learn.improve_policy(p, post, nominal, start, jtask, iters=cfg.policy_iters,
                                        lr=cfg.policy_lr, progress=cfg.progress)
            pred = propagate(p, post, nominal, start, jtask.goal, jtask.width, jtask.u_max)
        else:
            p, _ = learn.improve_policy_pilco(p, post, start, jtask, plant.horizon, iters=cfg.policy_iters,
                                              lr=cfg.policy_lr, progress=cfg.progress)
            pred = propagate_state(p, post, start, jtask.goal, jtask.width, jtask.u_max, plant.horizon)
        jax.block_until_ready(pred)
        times["policy_opt_s"] = time.perf_counter() - t
        state.update(params=p, prediction=pred, learn_times=times,
                     learning_time=state["learning_time"] + times["gp_fit_s"] + times["policy_opt_s"])

    metrics, solved = [d_["row"] for d_ in done], False
    if done:
        # Rebuild the state after the last completed rollout: its data, then (unless it ended the
        # run) the learning step it was followed by, which the kill interrupted or which is redone.
        state["learning_time"] = sum(r.get("gp_fit_s", 0.0) + r.get("policy_opt_s", 0.0) for r in metrics[1:])
        # the data of every completed rollout but the last (learn_from adds that one), and the
        # policy the last one ran (the one learning continues from)
        for d_ in done[:-1]:
            X, Y = residual_data(d_["traj"], nominal) if residual else dynamics_data(d_["traj"])
            state["X"] = X if state["X"] is None else np.concatenate([state["X"], X])
            state["Y"] = Y if state["Y"] is None else np.concatenate([state["Y"], Y])
        if len(done) > 1:
            state["params"] = runs.load_policy(resume, len(done))
        rng.bit_generator.state = done[-1]["rng_state"]
        last = metrics[-1]
        solved = bool(last["success"])
        print(f"resuming {rundir.path}: {len(done)} real rollout(s) completed"
              + ("; the last one solved the task" if solved else ""), flush=True)
        if not solved and len(done) < cfg.max_rollouts:
            learn_from(done[-1]["traj"])
    for n in range(len(done) + 1, cfg.max_rollouts + 1):
        if solved:
            break
        params, prediction, learn_times = state["params"], state["prediction"], state["learn_times"]
        X_all = state["X"]
        rundir.write_npz(f"policies/policy_{n:02d}.npz", **params._asdict())   # before the rollout
        # Line 4: apply pi^n to the real robot (the approximate model's run is the nominal).
        act = first_policy if n == 1 else policy_fn(params, task.u_max)
        traj = plants.rollout(plant, act, rng, noise=cfg.noise)
        success = plants.succeeded(plant, traj)
        cost = real_cost(plant, traj)
        x_pred, x_pred_cov = predicted_states(method, prediction, nominal)
        row = {"rollout": n, "real_cost": cost, "success": success, "status": traj.status,
               "predicted_J": None if prediction is None else float(jnp.sum(prediction.cost)),
               "rms_prediction_error": None if x_pred is None else _rms(traj.x_true, x_pred[: len(traj.x_true)]),
               "n_data": 0 if X_all is None else int(X_all.shape[0]),
               "n_gp_points": 0 if X_all is None else min(int(X_all.shape[0]), cfg.gp_max_points),
               "gp": None if X_all is None else ("fitc" if uses_sparse_gp(cfg, X_all.shape[0]) else "full"),
               **learn_times}
        empty = np.zeros((0,))
        meta = {"row": row, "rng_state": rng.bit_generator.state, "simulation_time_s": simulation_time}
        rundir.write_npz(f"rollouts/rollout_{n:02d}.npz", t=traj.t, x_true=traj.x_true, x_meas=traj.x_meas,
                         u=traj.u, qpos=traj.qpos,
                         xa=empty if nominal is None else nominal.xa, ua=empty if nominal is None else nominal.ua,
                         pred_mean=prediction.mean if residual and prediction is not None else empty,
                         pred_cov=prediction.cov if residual and prediction is not None else empty,
                         pred_x_mean=empty if x_pred is None else x_pred,
                         pred_x_cov=empty if x_pred_cov is None else x_pred_cov,
                         state_names=np.array(plant.state_names), status=traj.status, method=method,
                         meta=json.dumps(runs.jsonable(meta)))
        rundir.append_metrics(row)
        metrics.append(row)
        if n == 1:
            src = "random controls" if method == "pilco" else "pi^a"
        else:
            src = f"GP fit {learn_times['gp_fit_s']:.1f} s, policy opt {learn_times['policy_opt_s']:.1f} s"
        print(f"{label} {n}: {'real ' if label == 'rollout' else ''}cost {cost:6.2f}  success {'yes' if success else 'no '}  "
              f"[{src}]" + ("" if traj.status == "ok" else f"  ({traj.status})"), flush=True)
        if traj.status != "ok":
            raise UserError(f"{plant.path}: the real plant's {traj.status} in rollout {n} "
                            f"(recorded in {rundir.path}); check the MJCF's stiffness and timestep")
        if success:
            solved = True
            break
        if n == cfg.max_rollouts:
            break
        learn_from(traj)

    params = state["params"]
    evals = evaluate(plant, params, cfg, rng) if solved else []
    summary = {
        "solved": solved, "rollouts": len(metrics), "real_experience_s": len(metrics) * task.horizon_s,
        "simulation_time_s": simulation_time, "learning_time_s": state["learning_time"],
        "wall_time_s": time.perf_counter() - wall0, "method": method, "plant": plant.path,
        "seed": cfg.seed, "eval_success_rate": float(np.mean(evals)) if evals else None,
        "final_real_cost": metrics[-1]["real_cost"], "max_rollouts": cfg.max_rollouts,
        "resumed": resume is not None,
    }
    if extended is not None:
        summary["extended_from_max_rollouts"] = extended["max_rollouts"]
    rundir.write_npz("policies/final.npz", **params._asdict())
    if plots:
        from pirem import plots as plotting
        plotting.run_plots(rundir.path)
    summary["wall_time_s"] = time.perf_counter() - wall0 + (extended or {}).get("wall_time_s", 0.0)
    rundir.write_json("summary.json", summary)
    return summary | {"run_dir": rundir.path}


def evaluate(plant: plants.Plant, params, cfg: Config, rng) -> list[bool]:
    """Success of ``cfg.eval_rollouts`` rollouts from start + N(0, eval_start_std^2 I)
    (not counted as experience)."""
    act = policy_fn(params, plant.task.u_max)
    out = []
    for _ in range(cfg.eval_rollouts):
        x0 = plant.task.start + cfg.eval_start_std * rng.standard_normal(len(plant.task.start))
        out.append(plants.succeeded(plant, plants.rollout(plant, act, rng, x0=x0, noise=cfg.noise)))
    return out


def resume_main(args) -> int:
    """--resume RUN_DIR: the run's own plant, method and settings, from its config.json."""
    d = args.resume
    cfg_file = os.path.join(d, "config.json")
    if not os.path.isfile(cfg_file):
        raise UserError(f"--resume {d}: not a run directory (no config.json)")
    with open(cfg_file) as f:
        conf = json.load(f)
    extended = None
    summary_file = os.path.join(d, "summary.json")
    if os.path.isfile(summary_file):
        extended = _extension(d, summary_file, args.max_rollouts)
    elif args.max_rollouts is not None:
        n_done = len(runs.completed_rollouts(d))     # loads every rollout file: once
        if args.max_rollouts < n_done:
            raise UserError(f"--resume {d} --max-rollouts {args.max_rollouts}: the run already "
                            f"completed more rollouts than that; pass at least {n_done}")
    plant = plants.load(runs.plant_file(conf, d))
    if conf.get("approx_model", plant.approx.name) != plant.approx.name:
        raise UserError(f"--resume {d}: the run used approximate model '{conf['approx_model']}'; "
                        f"resuming runs made with --approx-effects is not supported")
    cfg = config_from_dict(conf["config"])
    if args.max_rollouts is not None and args.max_rollouts != cfg.max_rollouts:
        cfg = dataclasses.replace(cfg, max_rollouts=args.max_rollouts)
        # the new cap goes into config.json first, so a kill from here on resumes to it
        conf = conf | {"config": dataclasses.asdict(cfg),
                       "extensions": conf.get("extensions", []) + [
                           {"max_rollouts": args.max_rollouts, "code_version": runs.code_version(),
                            "previous_summary": extended}]}
        runs.RunDir(d).write_json("config.json", conf)
    if extended is not None:
        # kept, not deleted: the capped run's own summary
        os.replace(summary_file, os.path.join(d, f"summary.max{extended['max_rollouts']}.json"))
    if args.quiet:
        cfg = dataclasses.replace(cfg, progress=False)
    s = run(plant, cfg, None, plots=not args.no_plots, method=conf["method"], resume=d, extended=extended)
    print(f"{'solved' if s['solved'] else 'NOT solved'} in {s['rollouts']} real rollouts "
          f"({s['real_experience_s']:.0f} s of experience); run directory: {s['run_dir']}")
    return 0


def _extension(d: str, summary_file: str, max_rollouts: int | None) -> dict:
    """The summary of a finished run that ``--resume d --max-rollouts N`` may extend, or a
    UserError saying why it may not."""
    with open(summary_file) as f:
        prev = json.load(f)
    if max_rollouts is None:
        raise UserError(f"--resume {d}: the run is finished (summary.json exists); nothing to resume "
                        f"(add --max-rollouts N to extend a run that stopped unsolved)")
    if prev["solved"]:
        raise UserError(f"--resume {d} --max-rollouts {max_rollouts}: the run solved the task in "
                        f"{prev['rollouts']} rollouts; nothing to extend")
    if max_rollouts <= prev["rollouts"]:
        raise UserError(f"--resume {d} --max-rollouts {max_rollouts}: the run already has "
                        f"{prev['rollouts']} rollouts; pass more than that to extend it")
    return prev


def with_approx_effects(plant: plants.Plant, report: str) -> plants.Plant:
    """The plant with its approximate model corrected by the effects of a diagnosis report."""
    import hashlib

    from pirem import diagnose

    effs = diagnose.load_effects(report, plant.approx)
    with open(report, "rb") as f:
        tag = "effects-" + hashlib.sha1(f.read()).hexdigest()[:10]
    print(f"approximate model '{plant.approx.name}' + {len(effs)} effect(s) from {report}: "
          + (", ".join(f"{e.kind} on {e.joint}" for e in effs) or "none"))
    return dataclasses.replace(plant, approx=diagnose.corrected_model(plant.approx, effs, tag))


@exits_cleanly
def main(argv=None):
    args = parse_args(argv)
    if args.resume:
        return resume_main(args)
    if not args.plant:
        raise UserError("pass an MJCF plant, e.g. python -m pirem.train models/pendulum_wall.xml, "
                        "or --resume RUN_DIR")
    check_method(args.method)
    plant = plants.load(args.plant)
    if args.approx_effects and plant.derived is not None:
        raise UserError(f"--approx-effects: {args.plant} derives its approximate model from the file "
                        f"(pirem.approx 'mjcf'); add the effects to the MJCF instead")
    if args.approx_effects:
        plant = with_approx_effects(plant, args.approx_effects)
    overrides = list(args.set) + [f"seed={args.seed}"]
    if args.max_rollouts is not None:
        overrides.append(f"max_rollouts={args.max_rollouts}")
    if args.quiet:
        overrides.append("progress=false")
    cfg = with_overrides(Config(), overrides)
    backend = None
    if args.video:
        from pirem import render   # no MuJoCo GL context here: the video is made in a subprocess

        backend = render.find_gl_backend()
    s = run(plant, cfg, args.out, plots=not args.no_plots, method=args.method)
    print(f"{'solved' if s['solved'] else 'NOT solved'} in {s['rollouts']} real rollouts "
          f"({s['real_experience_s']:.0f} s of experience); simulation {s['simulation_time_s']:.1f} s, "
          f"learning {s['learning_time_s']:.1f} s, wall {s['wall_time_s']:.1f} s"
          + (f"; eval success {s['eval_success_rate']:.0%}" if s["eval_success_rate"] is not None else ""))
    print(f"run directory: {s['run_dir']}")
    if backend is not None:
        return render.render_in_subprocess(s["run_dir"], backend, ["--rollout", "last"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
