"""Algorithm 1's line 4, and the evaluation after it: rollouts on the real system (whatever
``--real`` names: :mod:`pirem.real`, through :func:`pirem.episode.run`), recorded in the run
directory.

A rollout that ran to its end, or that a state bound or the system itself stopped early, is a
completed rollout: written atomically (the commit point of rollout n) and learned from. One that a
fault (no reply, a dead driver) or Ctrl-C ended is written as ``rollouts/partial_NN.npz``, marked
with its status, and the run stops with one line: ``--resume`` then runs rollout n again.
"""
from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from pirem import dataset, discovery, episode, plant as plants, policy, profile, runs
from pirem.config import Config
from pirem.cost import saturating_cost
from pirem.errors import Interrupted, UserError
from pirem.state import LoopState, Setup

_costs = jax.jit(jax.vmap(saturating_cost, in_axes=(0, None, None)))   # c(x_t) of each state, eq. (1)


def real_cost(plant: plants.Plant, traj: plants.Trajectory) -> float:
    """sum_t c(x_t) of eq. (1) on the true states of a real rollout; a rollout stopped early
    counts each step it did not reach at the cost's maximum, 1."""
    c = _costs(np.asarray(traj.x_true, dtype=np.float64), np.asarray(plant.task.goal, dtype=np.float64),
               np.asarray(plant.task.cost_width, dtype=np.float64))
    return float(np.sum(c)) + max(plant.horizon + 1 - len(traj.x_true), 0)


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


def metrics_row(setup: Setup, state: LoopState, n: int, traj, x_pred) -> dict:
    """The metrics.jsonl row of rollout n."""
    g, X, pred = setup.cfg.gp, state.X, state.prediction
    k = len(traj.x_true)
    rms = None if x_pred is None else float(np.sqrt(np.mean((traj.x_true - x_pred[:k]) ** 2)))
    return {"rollout": n, "real_cost": real_cost(setup.plant, traj), "success": plants.succeeded(setup.plant, traj),
            "status": traj.status, "predicted_J": None if pred is None else float(jnp.sum(pred.cost)),
            "rms_prediction_error": rms, "n_data": 0 if X is None else int(X.shape[0]),
            "n_gp_points": 0 if X is None else min(int(X.shape[0]), g.max_points),
            "gp": None if X is None else ("fitc" if dataset.uses_sparse_gp(g, X.shape[0]) else "full"),
            **state.learn_times, "wall_s": time.perf_counter() - setup.wall0,
            **({"model_effects": [discovery.describe(a.report) for a in state.effects]} if setup.discover else {})}


def trajectory_arrays(setup: Setup, traj) -> dict:
    return {"t": traj.t, "x_true": traj.x_true, "x_meas": traj.x_meas, "u": traj.u, "qpos": traj.qpos,
            "state_names": np.array(setup.plant.state_names), "status": traj.status, "method": setup.method.name}


def write_rollout(setup: Setup, n: int, traj, state: LoopState, row: dict, rng, x_pred, x_pred_cov) -> None:
    """Rollout n's record (:func:`pirem.runs.write_rollout`): its trajectory, the nominal and
    prediction it was run against, its metrics row and the generator state after it."""
    empty, nom, pred = np.zeros((0,)), setup.nominal, state.prediction
    residual_pred = setup.method.residual and pred is not None
    runs.write_rollout(
        setup.rundir, n, {"row": row, "rng_state": rng.bit_generator.state, "simulation_time_s": setup.simulation_time},
        xa=empty if nom is None else nom.xa, ua=empty if nom is None else nom.ua,
        pred_mean=pred.mean if residual_pred else empty, pred_cov=pred.cov if residual_pred else empty,
        pred_x_mean=empty if x_pred is None else x_pred, pred_x_cov=empty if x_pred_cov is None else x_pred_cov,
        **trajectory_arrays(setup, traj))


def run_on_system(setup: Setup, n: int, act, rng) -> plants.Trajectory:
    """Rollout n of ``act`` on the real system; a fault or Ctrl-C writes the partial rollout and
    stops the run with one line (resumable)."""
    plant, where = setup.plant, setup.rundir.path
    try:
        traj = episode.run(setup.real, plant.task, plant.state_names, act, rng, plant.horizon,
                           noise=setup.cfg.noise)
    except episode.Interrupted as stop:
        setup.rundir.write_npz(runs.partial_name(n), **trajectory_arrays(setup, stop.traj))
        t = stop.traj.t[-1] if len(stop.traj.t) else 0.0
        raise Interrupted(f"interrupted during real rollout {n} at t={t:.2f}s: "
                          f"the system was stopped, the partial rollout is in {where}/{runs.partial_name(n)}; "
                          f"continue with --resume {where}") from None
    if traj.status.startswith(episode.FAULT):
        setup.rundir.write_npz(runs.partial_name(n), **trajectory_arrays(setup, traj))
        raise UserError(f"real rollout {n} ended by a {traj.status} (at t={traj.t[-1]:.2f}s; stopped with zero "
                        f"command, the partial rollout in {where}/{runs.partial_name(n)}); fix the system and "
                        f"continue with --resume {where}")
    return traj


def real_rollout(setup: Setup, state: LoopState, n: int, rng) -> tuple[plants.Trajectory, dict]:
    """Line 4: apply pi^n to the real robot (its policy written first), and record it."""
    plant = setup.plant
    setup.rundir.write_npz(runs.policy_name(n), **state.params._asdict())   # before the rollout
    act = setup.first_policy if n == 1 else policy.controller(state.params, plant.task.u_max)
    with profile.phase("real rollouts"):
        traj = run_on_system(setup, n, act, rng)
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
    if not episode.learnable(traj.status):
        raise UserError(f"{plant.path}: the real plant's {traj.status} in rollout {n} "
                        f"(recorded in {setup.rundir.path}); check the MJCF's stiffness and timestep")
    return traj, row


def evaluate(setup: Setup, params, cfg: Config, rng) -> list[bool]:
    """Success of ``cfg.eval.rollouts`` rollouts on the real system from start + N(0,
    eval.start_std^2 I) (not counted as experience)."""
    plant = setup.plant
    act = policy.controller(params, plant.task.u_max)
    out = []
    for _ in range(cfg.eval.rollouts):
        x0 = plant.task.start + cfg.eval.start_std * rng.standard_normal(len(plant.task.start))
        try:
            traj = episode.run(setup.real, plant.task, plant.state_names, act, rng, plant.horizon, x0, cfg.noise)
        except episode.Interrupted:
            raise Interrupted(f"interrupted during the evaluation: the system was stopped; continue with "
                              f"--resume {setup.rundir.path} (the evaluation runs again)") from None
        if traj.status.startswith(episode.FAULT):
            raise UserError(f"an evaluation rollout ended by a {traj.status}; fix the system and continue with "
                            f"--resume {setup.rundir.path} (the evaluation runs again)")
        out.append(plants.succeeded(plant, traj))
    return out
