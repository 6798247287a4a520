"""A plant's task: the ``pirem.*`` fields of its MJCF ``<custom>`` block and its actuators'
control ranges, read and checked (:func:`pirem.plant.load` is the one caller).

Bad input raises :class:`pirem.errors.UserError`: one line naming the file, the field and the fix.
"""
from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

from pirem.errors import UserError

REQUIRED_NUMERIC = ("start", "goal", "ctrl_dt", "horizon_s", "cost_width", "noise_std")


class Task(NamedTuple):
    approx: str
    start: np.ndarray
    goal: np.ndarray
    ctrl_dt: float
    horizon_s: float
    cost_width: np.ndarray
    noise_std: np.ndarray
    success_tol: dict
    u_max: np.ndarray          # (n_u,): each actuator's ctrlrange is [-u_max, u_max], in its ctrl units
    pia_bounds: dict = {}      # coord -> |x| bound while searching pi^a (pirem.pia_bounds)
    state_bounds: dict = {}    # coord -> |x| bound of a real rollout: beyond it the system is stopped

    @property
    def n_u(self) -> int:
        """The number of actuators: the length of every control vector u."""
        return int(np.size(self.u_max))




def parse_coord_values(text, state_names, path, field, example):
    """``coord:value ...`` (a text field of the task block) -> {coord: value}."""
    out = {}
    for item in text.split():
        coord, _, value = item.partition(":")
        if coord not in state_names:
            raise UserError(f"{path}: task field '{field}' names '{coord}', "
                            f"which is not a state ({', '.join(state_names)})")
        try:
            out[coord] = float(value)
        except ValueError:
            raise UserError(f"{path}: task field '{field}' item '{item}' is not "
                            f"coord:value, e.g. {example}") from None
        if not np.isfinite(out[coord]) or out[coord] <= 0:
            raise UserError(f"{path}: task field '{field}' item '{item}': the value must be a "
                            f"positive number, e.g. {example}")
    return out


def parse_success(text, state_names, path, field="pirem.success"):
    tol = parse_coord_values(text, state_names, path, field, "theta:0.2")
    if not tol:
        raise UserError(f"{path}: task field '{field}' is empty; add e.g. \"{state_names[0]}:0.2\"")
    return tol




def numbers(custom: dict, model, name: str, path: str, prefix: str = "pirem.") -> dict:
    """The numeric task fields, checked: start, goal, ctrl_dt, horizon_s, cost_width, noise_std
    (``custom``: PREFIX + name -> array; an MJCF's <custom> block, or a task file's fields with
    the prefix '')."""
    d = len(model.state_names)
    vals = {}
    for key in REQUIRED_NUMERIC:
        full = f"{prefix}{key}"
        if full not in custom:
            raise UserError(f"{path}: task field <numeric name=\"{full}\"> is missing; add it to <custom>")
        v = custom[full]
        if not np.all(np.isfinite(v)):
            raise UserError(f"{path}: task field '{full}' has a non-finite value")
        vals[key] = v
    for key in ("start", "goal", "noise_std"):
        if vals[key].shape != (d,):
            raise UserError(f"{path}: task field '{prefix}{key}' has {vals[key].size} values; "
                            f"the '{name}' state ({', '.join(model.state_names)}) needs {d}")
    if vals["cost_width"].size not in (1, d) or np.any(vals["cost_width"] <= 0):
        raise UserError(f"{path}: task field '{prefix}cost_width' must be 1 or {d} positive values")
    if np.any(vals["cost_width"] < 1e-6) or np.any(vals["cost_width"] > 1e6):
        raise UserError(f"{path}: task field '{prefix}cost_width' must lie in [1e-6, 1e6] (state units): the "
                        f"saturating cost exp(-d^2 / 2 w^2) underflows or flattens beyond that")
    for key in ("ctrl_dt", "horizon_s"):
        if vals[key].size != 1 or vals[key][0] <= 0:
            raise UserError(f"{path}: task field '{prefix}{key}' must be one positive number")
    if np.any(vals["noise_std"] < 0) or np.any(vals["noise_std"] > 1e3):
        raise UserError(f"{path}: task field '{prefix}noise_std' must lie in [0, 1e3] (state units)")
    for key in ("start", "goal"):
        if np.any(np.abs(vals[key]) > 1e6):
            raise UserError(f"{path}: task field '{prefix}{key}' has a value beyond +-1e6; states are in rad, m, "
                            f"rad/s and m/s")
    return vals


def control_range(mj, path: str, analytic: bool) -> np.ndarray:
    """u_max (n_u,): every actuator's symmetric ctrlrange, in actuator order. An analytic model
    drives one actuator; a derived one any number. Bad input: one line naming the actuator (a
    missing ctrlrange was reported with the other missing items: pirem.plant's contract check)."""
    if mj.nu == 0:
        raise UserError(f"{path}: the model has no actuator; add one, e.g. <actuator><motor joint=\"hinge\" "
                        f"ctrlrange=\"-5 5\"/></actuator>")
    if analytic and mj.nu != 1:
        raise UserError(f"{path}: an analytic approximate model drives one actuator; the model has {mj.nu}: "
                        f"use pirem.approx \"mjcf\" (the derived model drives any number)")
    u_max = []
    for a in range(mj.nu):
        name = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"#{a}"
        lo, hi = mj.actuator_ctrlrange[a]
        if not np.isclose(-lo, hi) or hi <= 0:
            raise UserError(f"{path}: actuator '{name}' ctrlrange must be symmetric, -u_max to u_max; got {lo:g} "
                            f"{hi:g}: the policy's squashed output spans [-u_max, u_max]")
        u_max.append(float(hi))
    return np.array(u_max)


MAX_SUBSTEPS = 100_000    # physics steps per control period
MAX_HORIZON_STEPS = 10_000  # control periods per rollout (the paper's horizons: 40-100)


def check_periods(mj, ctrl_dt: float, horizon_s: float, path: str) -> None:
    """The timestep, control period and horizon fit together, within sizes a run can take."""
    ts = float(mj.opt.timestep)
    if not (np.isfinite(ts) and ts > 0):
        raise UserError(f"{path}: <option timestep> is {ts}; it must be a positive number of seconds, e.g. 0.0005")
    if ctrl_dt / ts > MAX_SUBSTEPS + 0.5:
        raise UserError(f"{path}: pirem.ctrl_dt {ctrl_dt} is {ctrl_dt / ts:.3g} timesteps of {ts}; at most "
                        f"{MAX_SUBSTEPS} per control period: raise <option timestep> or lower pirem.ctrl_dt")
    if horizon_s / ctrl_dt > MAX_HORIZON_STEPS + 0.5:
        raise UserError(f"{path}: pirem.horizon_s {horizon_s} is {horizon_s / ctrl_dt:.3g} control periods; at most "
                        f"{MAX_HORIZON_STEPS} (the long-term prediction runs over every one): shorten it or "
                        f"raise pirem.ctrl_dt")
    n_sub = ctrl_dt / ts
    if abs(n_sub - round(n_sub)) > 1e-6 or round(n_sub) < 1:
        raise UserError(f"{path}: pirem.ctrl_dt {ctrl_dt} is not a multiple of the timestep "
                        f"{mj.opt.timestep}; change <option timestep> or pirem.ctrl_dt")
    steps = horizon_s / ctrl_dt
    if abs(steps - round(steps)) > 1e-6:
        raise UserError(f"{path}: pirem.horizon_s {horizon_s} is not a multiple of pirem.ctrl_dt {ctrl_dt}")
