"""A task without an MJCF: a TOML file with what a plant's ``<custom>`` block holds, for a real
system pirem can run but not read (:mod:`pirem.real`). For example (``models/pendulum_v1.toml``)::

    approx = "pendulum"             # the analytic approximate model (pirem.approx)
    start = [0.0, 0.0]              # x_0, in the model's state order (theta, theta_dot)
    goal = [3.141592653589793, 0.0]
    ctrl_dt = 0.05                  # s
    horizon_s = 4.0                 # s
    cost_width = 0.5                # sigma_c: one value, or one per coordinate
    noise_std = [0.01, 0.02]        # std of the measurement noise w
    success = "theta:0.3"           # coord:tol ... over the last 1 s
    u_max = [2.0]                   # one control limit per actuator, in its units (N m)
    state_bounds = "theta_dot:9"    # optional: a real rollout is stopped beyond these
    pia_bounds = ""                 # optional, as pirem.pia_bounds

    [constants]                     # the approximate model's constants, all of them
    m = 1.0
    ...

    draw = "draw/pendulum_v1.xml"   # optional: an MJCF pirem.render poses at each recorded state

    [real]                          # optional: the system --real defaults to, and how to read it
    system = "gymnasium:Pendulum-v1"

The ``[real]`` table is read by :mod:`pirem.real` (state map, placement). The approximate model
must be analytic: a derived (``mjcf``) model needs its MJCF, where the task goes in ``<custom>``.
Bad input raises UserError: one line naming the file, the field and the fix.
"""
from __future__ import annotations

import os

import numpy as np

from pirem import approx, task as tasks
from pirem.errors import UserError
from pirem.task import Task

try:
    import tomllib
except ModuleNotFoundError:   # Python 3.10
    import tomli as tomllib

FIELDS = ("approx", *tasks.REQUIRED_NUMERIC, "success", "u_max")
OPTIONAL = ("state_bounds", "pia_bounds", "constants", "real", "draw")


def read(path: str) -> dict:
    """The TOML document of a task file; UserError naming the file when it is not one."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as err:
        raise UserError(f"{path}: cannot read the task file ({err.strerror})") from None
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"{path}: not a valid TOML task file: {err}") from None


def load(path: str):
    """What :func:`pirem.plant.load` makes the plant of a task file from: (its Task, the analytic
    approximate model, its constants, the state coordinates that are hinge angles). The plant has
    no MjModel: the real system is given by ``--real`` or the file's ``[real]`` table."""
    doc = read(path)
    missing = [k for k in FIELDS if k not in doc]
    if missing:
        raise UserError("\n".join(f"{path}: task field '{k}' is missing; add it (see pirem/taskfile.py)"
                                  for k in missing))
    unknown = [k for k in doc if k not in FIELDS + OPTIONAL]
    if unknown:
        raise UserError(f"{path}: unknown task field '{unknown[0]}'; the fields are {', '.join(FIELDS + OPTIONAL)}")
    model = _model(doc["approx"], path)
    numeric = {}
    for k in tasks.REQUIRED_NUMERIC:
        try:
            numeric[k] = np.atleast_1d(np.asarray(doc[k], dtype=np.float64))
        except (TypeError, ValueError):
            raise UserError(f"{path}: task field '{k}' must be a number or a list of numbers") from None
    vals = tasks.numbers(numeric, model, model.name, path, prefix="")
    names = model.state_names
    text = {k: _text(doc, k, path) for k in ("success", "state_bounds", "pia_bounds")}
    success = tasks.parse_success(text["success"], names, path, "success")
    u_max = _u_max(doc["u_max"], path)
    ctrl_dt, horizon_s = float(vals["ctrl_dt"][0]), float(vals["horizon_s"][0])
    steps = horizon_s / ctrl_dt
    if abs(steps - round(steps)) > 1e-6 or steps > tasks.MAX_HORIZON_STEPS + 0.5:
        raise UserError(f"{path}: task field 'horizon_s' {horizon_s} must be a whole number of ctrl_dt {ctrl_dt}, "
                        f"at most {tasks.MAX_HORIZON_STEPS} of them")
    task = Task(model.name, vals["start"], vals["goal"], ctrl_dt, horizon_s,
                vals["cost_width"].reshape(()) if vals["cost_width"].size == 1 else vals["cost_width"],
                vals["noise_std"], success, u_max,
                tasks.parse_coord_values(text["pia_bounds"], names, path, "pia_bounds", "p:0.3"),
                tasks.parse_coord_values(text["state_bounds"], names, path, "state_bounds", "p:0.5"))
    angles = tuple(i for i, (j, kind) in enumerate(model.coords) if kind == "pos" and j not in model.slide_joints)
    return task, model, constants(doc, model, path), angles, drawing(doc, path)


def drawing(doc: dict, path: str) -> str | None:
    """``draw``: an MJCF that draws the system (the approximate model's joints by name, a camera),
    posed at each recorded state by pirem.render; a path relative to the task file, or None."""
    draw = doc.get("draw")
    if draw is None:
        return None
    full = os.path.join(os.path.dirname(os.path.abspath(path)), str(draw))
    if not isinstance(draw, str) or not os.path.isfile(full):
        raise UserError(f"{path}: task field 'draw' = {draw!r} is not a file (a path relative to the task file)")
    return full


def real_table(path: str) -> dict:
    """The task file's ``[real]`` table ({} when it has none)."""
    table = read(path).get("real", {})
    if not isinstance(table, dict):
        raise UserError(f"{path}: task field 'real' must be a table ([real])")
    return table


def constants(doc: dict, model, path: str) -> dict:
    """The ``[constants]`` table: every constant the analytic model has, no other."""
    table = doc.get("constants", {})
    need = dict(model.seed_params or {})
    if not isinstance(table, dict):
        raise UserError(f"{path}: task field 'constants' must be a table ([constants])")
    missing = [k for k in need if k not in table]
    if missing:
        raise UserError(f"{path}: [constants] lacks {', '.join(missing)} of model '{model.name}' "
                        f"(its constants: {', '.join(need)}); add e.g. {missing[0]} = {need[missing[0]]}")
    odd = [k for k in table if k not in need]
    if odd:
        raise UserError(f"{path}: [constants] has '{odd[0]}', which model '{model.name}' does not use "
                        f"(its constants: {', '.join(need)})")
    out = {}
    for k, v in table.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
            raise UserError(f"{path}: [constants] {k} must be a finite number")
        out[k] = float(v)
    return out


def _model(name, path: str):
    if name == "mjcf":
        raise UserError(f"{path}: task field 'approx' is 'mjcf', which derives the model from an MJCF; write the "
                        f"task in that file's <custom> block, or name an analytic model ({', '.join(approx.names())})")
    try:
        return approx.get(str(name))
    except KeyError:
        raise UserError(f"{path}: task field 'approx' names unknown approximate model '{name}'; "
                        f"known: {', '.join(approx.names())}") from None


def _text(doc: dict, key: str, path: str) -> str:
    v = doc.get(key, "")
    if not isinstance(v, str):
        raise UserError(f"{path}: task field '{key}' must be a string of coord:value items, e.g. \"theta:0.2\"")
    return v


def _u_max(v, path: str) -> np.ndarray:
    try:
        u = np.atleast_1d(np.asarray(v, dtype=np.float64))
    except (TypeError, ValueError):
        u = np.zeros(0)
    if u.ndim != 1 or u.size == 0 or not np.all(np.isfinite(u)) or np.any(u <= 0):
        raise UserError(f"{path}: task field 'u_max' must be one positive number per actuator, e.g. [2.0]")
    if u.size != 1:
        raise UserError(f"{path}: task field 'u_max' has {u.size} entries; an analytic approximate model "
                        f"drives one actuator")
    return u
