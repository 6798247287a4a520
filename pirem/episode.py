"""One rollout on a real system, whatever the system is: the protocol Algorithm 1's line 4 talks
to, and the one loop that runs a policy through it.

A real system (:class:`System`) does three things:

==========================  ===================================================================
``reset(x0) -> x``           go to the start state x0 (d,) and return the state reached (a system
                             that cannot be placed reports where it is)
``step(u) -> (x, t)``        hold the controls u (n_u,) for one control period; the state after it
                             and the time in s since the reset
``stop()``                   zero command: the system left safe (after every rollout, and at once
                             on a fault or Ctrl-C)
==========================  ===================================================================

and says whether its states are ``exact`` (a simulator's own: the rollout adds the task's
measurement noise w, as the paper does) or already measurements (a robot's sensors: used as
they are, x_true = x_meas). ``trace()`` returns what it recorded for videos (an MJCF plant: qpos
at every simulation step; others: an empty (0, 0) array). Implementations: the MJCF plant
(:class:`pirem.plant.Simulation`), Gymnasium environments and driver processes
(:mod:`pirem.real`).

:func:`run` enforces the command side's limits (each control clipped to its ±u_max) and ends a
rollout, with a zero command, on a :class:`Fault` (a stale or missing reply, a dead driver), a
diverged state (NaN or beyond :data:`DIVERGENCE_LIMIT`) or a state outside the task's
``state_bounds``; the reason is the trajectory's ``status``. Ctrl-C stops the system and raises
:class:`Interrupted` carrying the partial rollout.
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Protocol

import numpy as np

DIVERGENCE_LIMIT = 1e3   # |x| beyond this (rad, m, rad/s, m/s) counts as a diverged simulation
BOUNDS = "outside the state bounds"   # the status of a rollout a state bound ended (learned from)
ENDED = "ended by the system"          # ... that the system ended itself (learned from)
FAULT = "fault"                        # ... that a fault ended (recorded as partial; the run stops)


def learnable(status: str) -> bool:
    """Whether a rollout with this status is learned from: it ran to its end, or a state bound or
    the system itself stopped it early (its data up to there is good)."""
    return status == "ok" or status.startswith((BOUNDS, ENDED))


class Trajectory(NamedTuple):
    """One real rollout. t: (N+1,), x_true / x_meas: (N+1, d), u: (N, n_u),
    qpos: (N * n_substeps + 1, nq) at every simulation step of an MJCF plant ((0, 0) for a system
    that reports no such trace); status: 'ok' or why it ended."""

    t: np.ndarray
    x_true: np.ndarray
    x_meas: np.ndarray
    u: np.ndarray
    qpos: np.ndarray
    status: str


class System(Protocol):
    exact: bool

    def reset(self, x0: np.ndarray) -> np.ndarray: ...

    def step(self, u: np.ndarray) -> tuple[np.ndarray, float]: ...

    def stop(self) -> None: ...

    def trace(self) -> np.ndarray: ...


class Fault(Exception):
    """The system could not complete a step (no reply in time, a reply that breaks the
    protocol, a driver that died); its message says which, in one line."""


class Ended(Exception):
    """The system ended the rollout itself (a Gymnasium episode that terminated): the rollout
    stops there and is learned from, as one a state bound stopped."""


class Interrupted(Exception):
    """Ctrl-C during a rollout: the system was stopped; ``traj`` is the partial rollout."""

    def __init__(self, traj: Trajectory):
        super().__init__("interrupted")
        self.traj = traj


def diverged(x: np.ndarray, t: float) -> str | None:
    """Why the state x at time t (s) ends a rollout (NaN, or beyond DIVERGENCE_LIMIT), or None.
    The one divergence rule of every loop that steps a system: rollouts, recordings, environments."""
    if not np.all(np.isfinite(x)):
        return f"state diverged at t={t:.3f}s (NaN)"
    if np.max(np.abs(x)) > DIVERGENCE_LIMIT:
        return f"state diverged at t={t:.3f}s (beyond {DIVERGENCE_LIMIT})"
    return None


def out_of_bounds(x: np.ndarray, t: float, bounds: dict, names) -> str | None:
    """Why x breaks the task's ``state_bounds`` ({coord: |x| bound}), or None."""
    for coord, bound in bounds.items():
        v = x[names.index(coord)]
        if abs(v) > bound:
            return f"{BOUNDS} at t={t:.3f}s ({coord} = {v:.3g}, bound {bound:g}); stopped with zero command"
    return None


def controls(u, u_max: np.ndarray) -> np.ndarray:
    """A controller's output as the controls the system gets: (n_u,), each clipped to its
    [-u_max, u_max] (a scalar is the one actuator's control)."""
    u = np.asarray(u, dtype=np.float64).reshape(-1)
    if u.shape != u_max.shape:
        raise ValueError(f"a controller returned {u.size} controls; the plant has {u_max.size} actuators")
    return np.clip(u, -u_max, u_max)


def run(system: System, task, names, policy: Callable[[np.ndarray], np.ndarray], rng: np.random.Generator,
        horizon: int, x0: np.ndarray | None = None, noise: bool = True) -> Trajectory:
    """Run ``policy`` (measured state -> controls (n_u,)) on ``system`` for ``horizon`` control
    periods from x0 (default: the task's start). ``task``: a :class:`pirem.task.Task` (its
    u_max, noise_std, ctrl_dt and state_bounds); ``names``: the state's coordinate names.

    The controller sees x + w, w ~ N(0, diag(noise_std^2)) (the paper's w) on an ``exact``
    system (``noise`` False: x itself), a system's measurement as it is otherwise. A fault, a
    diverged state or a state bound ends the rollout early (zero command) with the reason in
    ``status``; the arrays then stop there."""
    d = len(names)
    x = np.asarray(system.reset(np.asarray(task.start if x0 is None else x0, dtype=np.float64)), np.float64)
    sd = task.noise_std if noise and system.exact else np.zeros(d)
    x_true, x_meas, us, status = [], [], [], "ok"
    try:
        for _ in range(horizon):
            x_true.append(x)
            x_meas.append(x + sd * rng.standard_normal(d) if system.exact else x)
            u = controls(policy(x_meas[-1]), task.u_max)
            us.append(u)
            try:
                x, t = system.step(u)
            except Fault as err:
                status = f"{FAULT}: {err}"
                break
            except Ended as err:
                status = f"{ENDED}: {err}"
                break
            x = np.asarray(x, np.float64)
            status = diverged(x, t) or out_of_bounds(x, t, task.state_bounds, names) or "ok"
            if status != "ok":
                break
        if status == "ok":
            x_true.append(x)
            x_meas.append(x + sd * rng.standard_normal(d) if system.exact else x)
    except KeyboardInterrupt:
        system.stop()
        raise Interrupted(_trajectory(task, system, x_true, x_meas, us, "interrupted (Ctrl-C)")) from None
    system.stop()
    return _trajectory(task, system, x_true, x_meas, us, status)


def _trajectory(task, system, x_true, x_meas, us, status) -> Trajectory:
    n = len(x_true)
    return Trajectory(np.arange(n) * task.ctrl_dt, np.array(x_true).reshape(n, -1), np.array(x_meas).reshape(n, -1),
                      np.array(us[: max(n - 1, 0)]).reshape(-1, task.n_u), system.trace(), status)
