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
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from pirem import gp, learn, plant as plants, policy, runs
from pirem.config import Config, with_overrides
from pirem.cost import saturating_cost
from pirem.errors import UserError, exits_cleanly
from pirem.predict import Nominal, propagate, residual_gp_input
from pirem.types import Gaussian


def residual_data(traj: plants.Trajectory, nominal: Nominal):
    """GP training set of eq. (7) from one real rollout: inputs (x^a_t, u^a_t, Delta_t),
    targets Delta x_{t+1} - Delta x_t, t = 0..n-1 (n = steps completed)."""
    n = traj.u.shape[0]
    xa, ua = np.asarray(nominal.xa), np.asarray(nominal.ua)
    dx = traj.x_meas - xa[: n + 1]
    du = traj.u - ua[:n]
    X = np.asarray(residual_gp_input(xa[:n], ua[:n], dx[:n], du))
    return X, dx[1:] - dx[:-1]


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
    sim = learn.ApproxSim(plant.approx, plant.approx_params, task.ctrl_dt, n_sub)
    jtask = learn.Task(jnp.asarray(task.start), jnp.asarray(task.goal),
                       jnp.asarray(task.cost_width), jnp.asarray(task.u_max))
    return sim, jtask


def initial_policy(plant: plants.Plant, cfg: Config, sim, jtask, key):
    """Algorithm 1, line 1: pi^a by gradient descent on the approximate model.
    Random centers spread over the start-goal distance (>= 1) in positions and
    >= 4 in velocities."""
    d = len(plant.state_names)
    spread = jnp.maximum(jnp.abs(jtask.goal - jtask.start), 1.0)
    spread = spread.at[d // 2:].set(jnp.maximum(spread[d // 2:], 4.0))
    pia, _ = learn.find_initial_policy(
        sim, jtask, plant.horizon, key, n_basis=cfg.n_basis, restarts=cfg.pia_restarts,
        iters=cfg.pia_iters, lr=cfg.pia_lr, n_starts=cfg.pia_starts, start_std=cfg.pia_start_std,
        spread=spread, progress=cfg.progress)
    return pia


def parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m pirem.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("plant", help="MJCF plant with its task, e.g. models/pendulum_wall.xml")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-rollouts", type=int, default=None, help="real rollouts at most (pi^a's included)")
    p.add_argument("--out", default=None, help="run directory (default runs/<plant>-pirem-seed<N>-<time>)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a setting of pirem.config.Config, e.g. --set policy_iters=500")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def run(plant: plants.Plant, cfg: Config, out: str | None, plots: bool = True) -> dict:
    wall0 = time.perf_counter()
    rundir = runs.RunDir.create(out, plant.name, "pirem", cfg.seed)
    task = plant.task
    rundir.write_json("config.json", {
        "plant": plant.path, "method": "pirem", "config": dataclasses.asdict(cfg),
        "task": task._asdict(), "approx_params": plant.approx_params,
        "sim_dt": plant.sim_dt, "n_substeps": plant.n_substeps, "horizon_steps": plant.horizon,
        "code_version": runs.code_version(), "argv": sys.argv,
    })
    rng = np.random.default_rng(cfg.seed)
    sim, jtask = approx_problem(plant, cfg)
    d = len(plant.state_names)

    # Line 1: pi^a on the approximate model ("simulation time").
    t = time.perf_counter()
    pia = initial_policy(plant, cfg, sim, jtask, jax.random.PRNGKey(cfg.seed))
    # Line 2: the nominal trajectory fixes the targets Delta x_g,t = x_g - x^a_t.
    nominal = jax.block_until_ready(learn.nominal_trajectory(sim, pia, jtask, plant.horizon))
    simulation_time = time.perf_counter() - t
    print(f"pi^a found on the approximate model '{plant.approx.name}' in {simulation_time:.1f} s")

    dx0 = Gaussian(jnp.zeros(d), jnp.diag(jnp.asarray(task.noise_std) ** 2 + 1e-8))
    params, prediction, learn_times = pia, None, {"gp_fit_s": 0.0, "policy_opt_s": 0.0}
    X_all, Y_all, metrics = np.zeros((0, 2 * d + 2)), np.zeros((0, d)), []
    solved, learning_time = False, 0.0
    for n in range(1, cfg.max_rollouts + 1):
        # Line 4: apply pi^n to the real robot (the approximate model's run is the nominal).
        traj = plants.rollout(plant, policy_fn(params, task.u_max), rng, noise=cfg.noise)
        success = plants.succeeded(plant, traj)
        cost = real_cost(plant, traj)
        xr_pred = np.asarray(nominal.xa) + (0.0 if prediction is None else np.asarray(prediction.mean))
        row = {"rollout": n, "real_cost": cost, "success": success, "status": traj.status,
               "predicted_J": None if prediction is None else float(jnp.sum(prediction.cost)),
               "rms_prediction_error": _rms(traj.x_true, xr_pred[: len(traj.x_true)]),
               "n_data": int(X_all.shape[0]), **learn_times}
        rundir.write_npz(f"rollouts/rollout_{n:02d}.npz", t=traj.t, x_true=traj.x_true, x_meas=traj.x_meas,
                         u=traj.u, qpos=traj.qpos, xa=nominal.xa, ua=nominal.ua,
                         pred_mean=np.zeros((0,)) if prediction is None else prediction.mean,
                         pred_cov=np.zeros((0,)) if prediction is None else prediction.cov,
                         state_names=np.array(plant.state_names), status=traj.status)
        rundir.write_npz(f"policies/policy_{n:02d}.npz", **params._asdict())
        rundir.append_metrics(row)
        metrics.append(row)
        src = "pi^a" if n == 1 else f"GP fit {learn_times['gp_fit_s']:.1f} s, policy opt {learn_times['policy_opt_s']:.1f} s"
        print(f"rollout {n}: real cost {cost:6.2f}  success {'yes' if success else 'no '}  "
              f"[{src}]" + ("" if traj.status == "ok" else f"  ({traj.status})"), flush=True)
        if traj.status != "ok":
            raise UserError(f"{plant.path}: the real plant's {traj.status} in rollout {n} "
                            f"(recorded in {rundir.path}); check the MJCF's stiffness and timestep")
        if success:
            solved = True
            break
        if n == cfg.max_rollouts:
            break
        # Line 5: X^d = X^r - X^a.
        X, Y = residual_data(traj, nominal)
        X_all, Y_all = np.concatenate([X_all, X]), np.concatenate([Y_all, Y])
        # Line 6: the residual GP.
        t = time.perf_counter()
        data = gp.make_data(X_all, Y_all, gp.capacity_for(len(X_all), cfg.gp_min_capacity))
        post, gp_params, _ = learn.fit_model(data, cfg.gp_steps)
        jax.block_until_ready(post)
        learn_times = {"gp_fit_s": time.perf_counter() - t}
        # Lines 7-10: policy improvement on the residual model.
        t = time.perf_counter()
        params, _ = learn.improve_policy(params, post, nominal, dx0, jtask, iters=cfg.policy_iters,
                                         lr=cfg.policy_lr, progress=cfg.progress)
        prediction = propagate(params, post, nominal, dx0, jtask.goal, jtask.width, jtask.u_max)
        jax.block_until_ready(prediction)
        learn_times["policy_opt_s"] = time.perf_counter() - t
        learning_time += learn_times["gp_fit_s"] + learn_times["policy_opt_s"]

    evals = evaluate(plant, params, cfg, rng) if solved else []
    summary = {
        "solved": solved, "rollouts": len(metrics), "real_experience_s": len(metrics) * task.horizon_s,
        "simulation_time_s": simulation_time, "learning_time_s": learning_time,
        "wall_time_s": time.perf_counter() - wall0, "method": "pirem", "plant": plant.path,
        "seed": cfg.seed, "eval_success_rate": float(np.mean(evals)) if evals else None,
        "final_real_cost": metrics[-1]["real_cost"],
    }
    rundir.write_npz("policies/final.npz", **params._asdict())
    if plots:
        from pirem import plots as plotting
        plotting.run_plots(rundir.path)
    summary["wall_time_s"] = time.perf_counter() - wall0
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


@exits_cleanly
def main(argv=None):
    args = parse_args(argv)
    plant = plants.load(args.plant)
    overrides = list(args.set) + [f"seed={args.seed}"]
    if args.max_rollouts is not None:
        overrides.append(f"max_rollouts={args.max_rollouts}")
    if args.quiet:
        overrides.append("progress=false")
    cfg = with_overrides(Config(), overrides)
    s = run(plant, cfg, args.out, plots=not args.no_plots)
    print(f"{'solved' if s['solved'] else 'NOT solved'} in {s['rollouts']} real rollouts "
          f"({s['real_experience_s']:.0f} s of experience); simulation {s['simulation_time_s']:.1f} s, "
          f"learning {s['learning_time_s']:.1f} s, wall {s['wall_time_s']:.1f} s"
          + (f"; eval success {s['eval_success_rate']:.0%}" if s["eval_success_rate"] is not None else ""))
    print(f"run directory: {s['run_dir']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
