"""``python -m pirem.record PLANT.xml --out DIR``: recordings from a MuJoCo plant.

Writes N trajectories as CSV recordings (``t``, the approximate model's state
columns, ``u``; see :mod:`pirem.recordings`) for :mod:`pirem.diagnose`:

- ``--policy random`` (default): random piecewise-constant excitation, u uniform
  in [-a u_max, a u_max] (a = ``--amplitude``, default 0.4), each value held for 0.1-0.6 s, sampled every ``--dt`` s,
  from start states perturbed around the plant's start (positions +-0.5 rad or
  +-0.2 m, velocities N(0, 0.5^2)).
- ``--policy RUN_DIR``: the final policy of a pirem.train run, closed loop on
  the noisy measured state, at the plant's control period.

States are read from MuJoCo's qpos/qvel (angles unwrapped) and written with
Gaussian measurement noise of std ``--noise`` (default: the plant's
pirem.noise_std).
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
from typing import Callable

import mujoco
import numpy as np

from pirem import jax_cache, plant as plants, policy, recordings, runs
from pirem.errors import ArgumentParser, UserError, exits_cleanly

AMPLITUDE = 0.4   # random excitation: fraction of u_max (at u_max the pendulum spins over the top for good)


def excitation(rng: np.random.Generator, n: int, dt: float, u_max: float,
               hold=(0.1, 0.6)) -> np.ndarray:
    """Piecewise-constant random controls in [-u_max, u_max], (n,)."""
    u = np.empty(n)
    k = 0
    while k < n:
        m = max(1, int(round(rng.uniform(*hold) / dt)))
        u[k:k + m] = rng.uniform(-u_max, u_max)
        k += m
    return u


def random_start(plant: plants.Plant, rng: np.random.Generator) -> np.ndarray:
    x0 = np.array(plant.task.start, dtype=float)
    for i, (joint, kind) in enumerate(plant.approx.coords):
        if kind == "pos":
            x0[i] += rng.uniform(-1, 1) * (0.2 if joint in plant.approx.slide_joints else 0.5)
        else:
            x0[i] += 0.5 * rng.standard_normal()
    return x0


def simulate(plant: plants.Plant, x0, controls: np.ndarray | Callable, n: int, dt: float,
             mj: mujoco.MjModel | None = None, applied: Callable | None = None,
             noise_std=None, rng=None):
    """Step MuJoCo for n samples of dt seconds. ``controls``: (n,) array or a function of
    the measured state. ``applied(data) -> (nv,)`` sets qfrc_applied before every step
    (for physics MJCF cannot express). Returns t (n+1,), x_true, x_meas (n+1, d) and u as a
    recording holds it: (n+1,) for one actuator, (n+1, n_u) for several (the last row unused)."""
    mj = plant.model if mj is None else mj
    n_sub = dt / mj.opt.timestep
    if abs(n_sub - round(n_sub)) > 1e-6 or round(n_sub) < 1:
        raise UserError(f"{plant.path}: --dt {dt} is not a multiple of the timestep {mj.opt.timestep}")
    n_sub = int(round(n_sub))
    data = mujoco.MjData(mj)
    plant.set_state(data, np.asarray(x0, dtype=float))
    mujoco.mj_forward(mj, data)
    d = len(plant.state_names)
    sd = np.zeros(d) if noise_std is None else np.broadcast_to(np.asarray(noise_std, float), (d,))
    rng = np.random.default_rng(0) if rng is None else rng
    xs, xm, us = [plant.state(data)], [], []
    xm.append(xs[0] + sd * rng.standard_normal(d))
    u_max = plant.task.u_max
    for k in range(n):
        u = plants.controls(controls[k] if not callable(controls) else controls(xm[-1]), u_max)
        us.append(u)
        plants.advance(mj, data, u, n_sub, applied)
        x = plant.state(data)
        why = plants.diverged(x, data.time)
        if why:
            raise UserError(f"{plant.path}: the simulation diverged ({why}); "
                            f"check the MJCF's stiffness and timestep")
        xs.append(x)
        xm.append(x + sd * rng.standard_normal(d))
    us.append(np.zeros(plant.task.n_u))
    us = np.array(us)
    return np.arange(n + 1) * dt, np.array(xs), np.array(xm), us[:, 0] if plant.task.n_u == 1 else us


def control_names(plant: plants.Plant) -> tuple[str, ...]:
    """A plant's recordings' control columns: ``u`` for one actuator, ``u_ACTUATOR`` for each of
    several, as the diagnosis reads them (:attr:`pirem.diagnose.Problem.controls`)."""
    from pirem.diagnose.problem import Problem

    return Problem.for_plant(plant).controls


def late_commands(delays: dict) -> Callable:
    """A ``command`` for :func:`record_model`: actuator a receives, at time t, the command that
    was current at t - delays[a] s (the first command held before a recording began; a new
    recording is seen by its time starting over)."""
    s = {"changes": [], "last": -1.0}

    def command(t, u):
        if t < s["last"] or not s["changes"]:
            s["changes"] = [(-np.inf, u.copy())]
        if not np.array_equal(u, s["changes"][-1][1]):
            s["changes"].append((t, u.copy()))
        s["last"] = t
        c = u.copy()
        for a, tau in delays.items():
            c[a] = [v for tt, v in s["changes"] if tt <= t - tau + 1e-12][-1][a]
        return c
    return command


def record_model(path: str, out: str, n: int = 8, seconds: float = 10.0, dt: float = 0.02, noise=None,
                 seed: int = 0, amplitude=AMPLITUDE, mj: mujoco.MjModel | None = None,
                 prefix: str = "traj", command: Callable | None = None) -> list[str]:
    """Recordings of any MuJoCo model (no pirem task fields): its hinge and slide joints' state
    (``JOINT``, ``JOINT_dot`` in file order) and one control column per actuator (``u``, or
    ``u_ACTUATOR`` for several), each actuator excited independently with piecewise-constant
    values in the middle ``amplitude`` of its ctrlrange (+-amplitude where it has none), from
    qpos0 perturbed (positions +-0.5 rad or +-0.2 m, velocities N(0, 0.5^2)); noise std
    ``noise`` (default 0). ``mj``: the model to simulate instead of the file's (a "real" one);
    ``command(time, u) -> ctrl``: what reaches its actuators at every physics step when the
    recorded command is u (a "real" command path: a delay, a gain; default u itself)."""
    from pirem.diagnose.problem import mjcf_problem

    check_sizes(n, seconds, dt, noise, amplitude)
    prob = mjcf_problem(path, mj)
    mj = prob.mj
    if not mj.nu:
        raise UserError(f"{path}: the model has no actuator, so there is no control to excite it with")
    n_sub = dt / mj.opt.timestep
    if abs(n_sub - round(n_sub)) > 1e-6 or round(n_sub) < 1:
        raise UserError(f"{path}: --dt {dt} is not a multiple of the timestep {mj.opt.timestep}")
    steps, rng, sd = int(round(seconds / dt)), np.random.default_rng(seed), float(noise or 0.0)
    lo = np.where(mj.actuator_ctrllimited, mj.actuator_ctrlrange[:, 0], -1.0)
    hi = np.where(mj.actuator_ctrllimited, mj.actuator_ctrlrange[:, 1], 1.0)
    mid, half = 0.5 * (lo + hi), 0.5 * amplitude * (hi - lo)
    st = prob.steps

    def one(i: int, tmp: str) -> str:
        data = mujoco.MjData(mj)
        for j, adr, dof in zip(prob.joints, st.qpos_adr, st.dofs):
            data.qpos[adr] += rng.uniform(-1, 1) * (0.2 if prob.is_slide(j) else 0.5)
            data.qvel[dof] = 0.5 * rng.standard_normal()
        u = np.stack([mid[a] + excitation(rng, steps + 1, dt, half[a]) for a in range(mj.nu)], axis=1)
        for a in np.flatnonzero(mj.actuator_actadr >= 0):   # a filter starts settled on its first command
            data.act[mj.actuator_actadr[a]] = np.clip(u[0, a], lo[a], hi[a]) if mj.actuator_ctrllimited[a] else u[0, a]
        xs = []
        for k in range(steps + 1):
            x = np.empty(len(prob.model.state_names))
            x[st.pos_idx], x[st.vel_idx] = data.qpos[st.qpos_adr], data.qvel[st.dofs]
            why = plants.diverged(x, data.time)
            if why:
                raise UserError(f"{path}: the simulation diverged ({why}); check the MJCF's stiffness and timestep")
            xs.append(x)
            if command is None:
                data.ctrl[:] = u[k]
                mujoco.mj_step(mj, data, nstep=int(round(n_sub)))
            else:
                for _ in range(int(round(n_sub))):
                    data.ctrl[:] = command(data.time, u[k])
                    mujoco.mj_step(mj, data)
        xm = np.array(xs) + sd * rng.standard_normal((steps + 1, len(prob.model.state_names)))
        name = f"{prefix}_{i:03d}.csv"
        recordings.write_csv(os.path.join(tmp, name), np.arange(steps + 1) * dt, xm, u,
                             prob.model.state_names, prob.controls)
        return name

    return write_atomically(out, n, one)


def write_atomically(out: str, n: int, one: Callable) -> list[str]:
    """``one(i, tmp) -> file name`` for i < n into a temporary directory beside ``out``, then moved
    into ``out`` (created) at once; nothing is left behind if any of them fails."""
    parent = os.path.dirname(os.path.abspath(out))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".record-", dir=parent)
    try:
        files = [os.path.join(out, one(i, tmp)) for i in range(n)]
        if os.path.isdir(out):
            _move_into(tmp, out)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return files


def _move_into(tmp: str, out: str) -> None:
    for f in os.listdir(tmp):
        os.replace(os.path.join(tmp, f), os.path.join(out, f))
    os.rmdir(tmp)


def load_policy(run_dir: str, plant: plants.Plant):
    path = os.path.join(run_dir, "policies", "final.npz")
    if not os.path.isfile(path):
        raise UserError(f"--policy {run_dir}: no policies/final.npz; pass 'random' or a finished pirem.train run")
    return policy.controller(runs.load_policy_file(path), plant.task.u_max)


MAX_RECORDINGS, MAX_SAMPLES = 10_000, 1_000_000


def check_sizes(n: int, seconds: float, dt: float, noise, amplitude) -> None:
    """The flags of a recording set, within what a run can take (UserError, one line, otherwise)."""
    if not 1 <= n <= MAX_RECORDINGS:
        raise UserError(f"--n {n}: must be 1 to {MAX_RECORDINGS} recordings")
    if not (np.isfinite(seconds) and seconds > 0 and np.isfinite(dt) and dt > 0):
        raise UserError(f"--seconds {seconds}, --dt {dt}: both must be positive numbers of seconds")
    if not 2 <= seconds / dt <= MAX_SAMPLES:
        raise UserError(f"--seconds {seconds} at --dt {dt} is {seconds / dt:.3g} samples; a recording takes 2 to "
                        f"{MAX_SAMPLES:g}")
    amps = np.asarray(amplitude, dtype=float)
    if not (np.all(np.isfinite(amps)) and np.all(amps > 0) and np.all(amps <= 1)):
        raise UserError(f"--amplitude {amplitude}: must be in (0, 1], a fraction of u_max")
    sd = None if noise is None else np.asarray(noise, dtype=float)
    if sd is not None and not (np.all(np.isfinite(sd)) and np.all(sd >= 0) and np.all(sd <= 1e3)):
        raise UserError(f"--noise {noise}: must be a standard deviation in [0, 1e3] (state units)")


def record(plant: plants.Plant, out: str, n: int = 8, seconds: float = 10.0, dt: float = 0.02,
           noise=None, seed: int = 0, policy: str = "random", mj=None, applied=None,
           amplitude=AMPLITUDE, prefix: str = "traj", system=None) -> list[str]:
    """Write n recordings to the directory ``out`` (created; written complete or not at all).
    ``amplitude``: a fraction of u_max, or one per trajectory. ``system``: a real system
    (:mod:`pirem.real`) to record from instead of the plant's MJCF, at the task's control period."""
    check_sizes(n, seconds, dt, noise, amplitude)
    amps = np.broadcast_to(np.asarray(amplitude, dtype=float), (n,))
    noise = plant.task.noise_std if noise is None else noise
    act = None
    if policy != "random":
        act = load_policy(policy, plant)
        dt = plant.task.ctrl_dt
    if system is not None:
        dt = plant.task.ctrl_dt   # a real system steps at the task's control period
    steps = int(round(seconds / dt))
    rng = np.random.default_rng(seed)

    def one(i: int, tmp: str) -> str:
        x0 = random_start(plant, rng)
        controls = act if act is not None else np.stack(
            [excitation(rng, steps, dt, amps[i] * u_max) for u_max in plant.task.u_max], axis=1)
        if system is None:
            t, _, xm, u = simulate(plant, x0, controls, steps, dt, mj=mj, applied=applied,
                                   noise_std=noise, rng=rng)
        else:
            t, xm, u = through(system, plant, x0, controls, steps, noise, rng)
        name = f"{prefix}_{i:03d}.csv"
        recordings.write_csv(os.path.join(tmp, name), t, xm, u, plant.state_names, control_names(plant))
        return name

    return write_atomically(out, n, one)


def through(system, plant: plants.Plant, x0, controls, steps: int, noise, rng):
    """One recording from a real system (:func:`pirem.episode.run`): controls (steps, n_u) in
    turn, or a policy of the measured state; (t, x_meas, u as :func:`simulate` returns it)."""
    from pirem import episode

    seq = iter(controls) if not callable(controls) else None
    task = plant.task._replace(noise_std=np.broadcast_to(np.asarray(noise, float), (len(plant.state_names),)))
    traj = episode.run(system, task, plant.state_names, controls if seq is None else (lambda x: next(seq)), rng,
                       steps, x0)
    if not episode.learnable(traj.status) or len(traj.t) < 2:
        raise UserError(f"--real: a recording ended by a {traj.status}; nothing was written")
    u = np.vstack([traj.u, np.zeros((1, plant.task.n_u))])
    return traj.t, traj.x_meas, u[:, 0] if plant.task.n_u == 1 else u


def parse_args(argv):
    p = ArgumentParser(prog="python -m pirem.record", description=__doc__.split("\n\n")[0])
    p.add_argument("plant", help="MJCF plant with its task, e.g. models/pendulum_wall.xml, or any MuJoCo model "
                                 "with hinge and slide joints (random excitation of every actuator)")
    p.add_argument("--policy", default="random", help="'random' (default) or a pirem.train run directory")
    p.add_argument("--n", type=int, default=8, help="number of trajectories (default 8)")
    p.add_argument("--seconds", type=float, default=10.0, help="length of each (default 10 s)")
    p.add_argument("--dt", type=float, default=0.02, help="sample period for random excitation (default 0.02 s)")
    p.add_argument("--amplitude", type=float, default=AMPLITUDE,
                   help=f"random excitation amplitude as a fraction of u_max (default {AMPLITUDE})")
    p.add_argument("--noise", type=float, default=None,
                   help="measurement noise std (default: the plant's; 0 for a model without a task)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output directory (must not hold recordings already)")
    p.add_argument("--real", metavar="SYSTEM", default=None,
                   help="record from a real system (as pirem.train --real: gymnasium:ID, driver:'COMMAND', "
                        "tcp:HOST:PORT, ...) at the task's control period, instead of the plant's MJCF")
    return p.parse_args(argv)


@exits_cleanly
def main(argv=None):
    args = parse_args(argv)
    jax_cache.enable()
    path = plants.resolve(args.plant)
    if os.path.exists(args.out) and (not os.path.isdir(args.out) or os.listdir(args.out)):
        raise UserError(f"--out {args.out}: exists and is not an empty directory; pass a new one")
    if not plants.has_task(path):
        if args.policy != "random":
            raise UserError(f"--policy {args.policy}: {path} has no pirem task, so no trained policy; "
                            f"use --policy random")
        files = record_model(path, args.out, args.n, args.seconds, args.dt, args.noise, args.seed, args.amplitude)
        print(f"wrote {len(files)} recordings of {args.seconds:g} s to {args.out}")
        return 0
    plant = plants.load(path)
    system = None
    if args.real or plant.model is None:
        from pirem import real

        system = real.open_system(plant, real.spec_for(plant, args.real), args.seed)
    try:
        files = record(plant, args.out, args.n, args.seconds, args.dt, args.noise, args.seed, args.policy,
                       amplitude=args.amplitude, system=system)
    finally:
        if system is not None:
            real.close(system)
    print(f"wrote {len(files)} recordings of {args.seconds:g} s to {args.out} "
          f"(columns t, {', '.join(plant.state_names)}, u)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
