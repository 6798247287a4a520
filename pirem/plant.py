"""A plant is one MJCF file: the real system (stepped by MuJoCo) and its task.

The task lives in the file's ``<custom>`` block, so the path alone is a
complete experiment:

=====================  ======================================================
``pirem.approx``       text: name of the analytic approximate model, or
                       ``mjcf``: the approximate model is this file with the
                       elements of pirem.unmodeled made inert (pirem.derived)
``pirem.start``        numeric (d,): start state x_0
``pirem.goal``         numeric (d,): goal state x_g
``pirem.ctrl_dt``      numeric: control period dt in s
``pirem.horizon_s``    numeric: rollout length T in s
``pirem.cost_width``   numeric () or (d,): sigma_c of the saturating cost
``pirem.noise_std``    numeric (d,): std of the Gaussian measurement noise w
``pirem.success``      text: ``coord:tol ...``, e.g. ``theta:0.2``
``pirem.unmodeled``    text: the elements the approximate model leaves out
                       (tendons, geoms' contacts, equalities, JOINT.ATTR joint
                       forces; see pirem.derived). Required with ``mjcf``;
                       optional with an analytic model (tests make them inert)
``pirem.pia_bounds``   text (optional): ``coord:bound ...``, e.g. ``p:0.3``:
                       while pi^a is searched on the approximate model, its
                       trajectory is penalised where |x_coord| > bound (the
                       region where the approximate model is trusted; a
                       tether the model leaves out, for instance)
``pirem.state_bounds`` text (optional): ``coord:bound ...``: a real rollout
                       whose state leaves |x_coord| <= bound is stopped there
                       with zero command (a track's end, a joint's safe range)
=====================  ======================================================

u_max is the actuators' ``ctrlrange``s, one per actuator (a derived model drives any number, an
analytic one one); the simulation timestep is the MJCF's
``<option timestep>``; ``ctrl_dt`` must be a multiple of it.
"""
from __future__ import annotations

import importlib.resources
import os
from dataclasses import dataclass, field
from typing import Callable

import mujoco
import numpy as np

from pirem import approx, derived as derived_models, episode, task as tasks, taskfile
from pirem.approx import check as approx_check
from pirem.episode import DIVERGENCE_LIMIT, Trajectory, controls, diverged  # noqa: F401 (re-exported)
from pirem.errors import UserError
from pirem.task import Task


@dataclass(frozen=True)
class Plant:
    path: str
    name: str
    model: mujoco.MjModel | None = field(repr=False)   # the real system's MJCF (None: a task file's plant)
    task: Task
    approx: approx.ApproxModel = field(repr=False)
    approx_params: dict = field(repr=False)
    pos_idx: np.ndarray = field(repr=False)   # state coordinates that are joint positions
    pos_adr: np.ndarray = field(repr=False)   # ... and their qpos addresses
    vel_idx: np.ndarray = field(repr=False)   # state coordinates that are joint velocities
    vel_adr: np.ndarray = field(repr=False)   # ... and their qvel addresses
    angle_idx: tuple = ()                      # state coordinates that are hinge angles (compared mod 2 pi)
    derived: mujoco.MjModel | None = field(default=None, repr=False)  # route (b): the approximate model
    derived_marks: str = ""                    # ... and what it leaves out (pirem.unmodeled, resolved)
    drawing: mujoco.MjModel | None = field(default=None, repr=False)  # a task file's MJCF to draw it with

    def state(self, data: mujoco.MjData) -> np.ndarray:
        """The approximate model's state x read from MuJoCo's qpos / qvel."""
        x = np.empty(len(self.state_names))
        x[self.pos_idx] = data.qpos[self.pos_adr]
        x[self.vel_idx] = data.qvel[self.vel_adr]
        return x

    def set_state(self, data: mujoco.MjData, x: np.ndarray) -> None:
        data.qpos[self.pos_adr] = x[self.pos_idx]
        data.qvel[self.vel_adr] = x[self.vel_idx]

    def posed(self, xs: np.ndarray) -> np.ndarray:
        """qpos (len(xs), nq) of the MJCF at each state x (the joints outside the state at qpos0)."""
        data, out = mujoco.MjData(self.model), []
        for x in xs:
            data.qpos[:] = self.model.qpos0
            self.set_state(data, x)
            out.append(data.qpos.copy())
        return np.array(out)

    @property
    def sim_dt(self) -> float:
        """The MJCF's timestep (s); a task file's plant (no MjModel): the control period."""
        return self.task.ctrl_dt if self.model is None else float(self.model.opt.timestep)

    @property
    def n_substeps(self) -> int:
        return int(round(self.task.ctrl_dt / self.sim_dt))

    @property
    def horizon(self) -> int:
        """Number of control steps N = T / dt."""
        return int(round(self.task.horizon_s / self.task.ctrl_dt))

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.approx.state_names


def custom_fields(mj: mujoco.MjModel) -> dict:
    """The model's <custom> block: text fields as str, numeric fields as float arrays."""
    out = {}
    for i in range(mj.ntext):
        name = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_TEXT, i)
        adr, size = mj.text_adr[i], mj.text_size[i]
        out[name] = bytes(mj.text_data[adr:adr + size - 1]).decode()
    for i in range(mj.nnumeric):
        name = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_NUMERIC, i)
        adr, size = mj.numeric_adr[i], mj.numeric_size[i]
        out[name] = np.array(mj.numeric_data[adr:adr + size], dtype=np.float64)
    return out


def shipped() -> dict[str, str]:
    """The plants that ship with the package (``models/*.xml`` and the task files
    ``models/*.toml``, package data): name -> path."""
    root = importlib.resources.files("pirem") / "models"
    if not root.is_dir():
        return {}
    return {os.path.splitext(f.name)[0]: str(f) for f in sorted(root.iterdir(), key=lambda f: f.name)
            if f.name.endswith((".xml", ".toml"))}


def resolve(path: str) -> str:
    """An MJCF path as given, or a shipped plant: its name (``pendulum_wall``), its file name
    (``pendulum_wall.xml``) or its repository path (``models/pendulum_wall.xml``) where that
    path is not a file from the current directory. Bad input raises UserError (one line)."""
    if os.path.isfile(path):
        return path
    head, base = os.path.split(path)
    name = os.path.splitext(base)[0] if base.endswith((".xml", ".toml")) else base
    ships = shipped()
    if head in ("", "models") and name in ships:
        return ships[name]
    raise UserError(f"{path}: no such file; pass the path of an MJCF plant or the name of a shipped "
                    f"one ({', '.join(ships) or 'none installed'}), e.g. models/pendulum_wall.xml")


def has_task(path: str) -> bool:
    """Whether an MJCF file is a pirem plant (a ``<custom>`` field named ``pirem.*``) rather than a
    plain MuJoCo model; a file MuJoCo cannot compile counts as a plant (:func:`load` says why)."""
    try:
        mj = mujoco.MjModel.from_xml_path(resolve(path))
    except ValueError:
        return True
    return any(k.startswith("pirem.") for k in custom_fields(mj))


def load(path: str) -> Plant:
    """Load an MJCF plant and its task (a path, or a shipped plant's name: :func:`resolve`).
    Bad input raises UserError (one line)."""
    path = resolve(path)
    if path.endswith(".toml"):
        task, model, params, angles, draw = taskfile.load(path)
        maps, drawing = [np.zeros(0, int)] * 4, None
        if draw is not None:
            try:
                drawing = mujoco.MjModel.from_xml_path(draw)
            except ValueError as err:
                raise UserError(f"{path}: its draw file {draw} is not a valid MJCF model: "
                                f"{str(err).strip().splitlines()[0]}") from None
            maps = [np.array(m, int) for m in _state_map(drawing, model, model.name, draw)[:4]]
        return Plant(path, os.path.splitext(os.path.basename(path))[0], None, task, model, params,
                     *maps, angles, drawing=drawing)
    try:
        mj = mujoco.MjModel.from_xml_path(path)
    except ValueError as err:
        first = str(err).strip().splitlines()
        raise UserError(f"{path}: not a valid MJCF model: {' '.join(first[:2])}") from None
    custom = custom_fields(mj)
    name, model, derived_mj, marks = _approx_model(mj, custom, path)
    _check_contract(mj, custom, model, name, path)
    vals = tasks.numbers(custom, model, name, path)
    success = tasks.parse_success(custom.get("pirem.success", ""), model.state_names, path)
    pia_bounds = tasks.parse_coord_values(custom.get("pirem.pia_bounds", ""), model.state_names, path,
                                          "pirem.pia_bounds", "p:0.3")
    state_bounds = tasks.parse_coord_values(custom.get("pirem.state_bounds", ""), model.state_names, path,
                                            "pirem.state_bounds", "p:0.5")
    u_max = tasks.control_range(mj, path, analytic=derived_mj is None)
    ctrl_dt, horizon_s = float(vals["ctrl_dt"][0]), float(vals["horizon_s"][0])
    tasks.check_periods(mj, ctrl_dt, horizon_s, path)
    pos_idx, pos_adr, vel_idx, vel_adr, angle_idx = _state_map(mj, model, name, path)
    try:
        params = model.read_params(mj)
    except KeyError as err:
        raise UserError(f"{path}: approximate model '{name}' needs element {err}") from None
    if derived_mj is None:   # an analytic model: its conventions and constants against the file's
        inert = derived_models.without(mj, derived_models.parse_marks(mj, custom.get("pirem.unmodeled", ""), path))
        approx_check.check(inert, (pos_idx, pos_adr, vel_idx, vel_adr), model, params, float(u_max[0]), path)
    if derived_mj is not None:     # the copy has no joint limits: the search stays inside the file's ranges
        pia_bounds = {**joint_range_bounds(mj, model), **pia_bounds}
    task = Task(name, vals["start"], vals["goal"], ctrl_dt, horizon_s,
                vals["cost_width"].reshape(()) if vals["cost_width"].size == 1 else vals["cost_width"],
                vals["noise_std"], success, u_max, pia_bounds, state_bounds)
    return Plant(path, os.path.splitext(os.path.basename(path))[0], mj, task, model, params,
                 np.array(pos_idx, int), np.array(pos_adr, int), np.array(vel_idx, int),
                 np.array(vel_adr, int), tuple(angle_idx), derived_mj, " ".join(map(str, marks)))


def joint_range_bounds(mj: mujoco.MjModel, model) -> dict:
    """{coordinate: bound} for the π^a search (``pirem.pia_bounds``'s form, |q| <= bound) from the
    file's limited joints whose range holds 0: min(-lo, hi). A derived model's copy leaves joint
    limits out, so a plan may run a cart past its rail's end, which the real cart then meets (the
    tethered dm_control cart-pole with friction: planned to -2.2 m on a rail of +-1.8 m, 0 % of
    50 real rollouts); with the bound the search keeps inside the range. A coordinate named in
    ``pirem.pia_bounds`` keeps its own bound."""
    out = {}
    for name, (joint, kind) in zip(model.state_names, model.coords):
        jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, joint)
        lo, hi = (float(v) for v in mj.jnt_range[jid])
        if kind == "pos" and mj.jnt_limited[jid] and lo < 0.0 < hi:
            out[name] = min(-lo, hi)
    return out


def _approx_model(mj, custom: dict, path: str):
    """pirem.approx: (its name, the ApproxModel, the derived MjModel or None, the marks)."""
    if "pirem.approx" not in custom:
        raise UserError(f"{path}: no task: add <custom><text name=\"pirem.approx\" data=\"pendulum\"/> "
                        f"and the other pirem.* fields (see pirem/plant.py)")
    name = custom["pirem.approx"].strip()
    derived_mj, marks = None, []
    if name == derived_models.NAME:
        model = derived_models.state_model(mj, path)
        derived_mj, marks = derived_models.derive(mj, custom.get("pirem.unmodeled", ""), path)
    else:
        try:
            model = approx.get(name)
        except KeyError:
            raise UserError(f"{path}: custom text 'pirem.approx' names unknown approximate model "
                            f"'{name}'; known: {', '.join(approx.names())}, or "
                            f"'{derived_models.NAME}' (derived from this file)") from None
    return name, model, derived_mj, marks


def _check_contract(mj, custom: dict, model, name: str, path: str) -> None:
    """Everything the contract needs that is simply absent, one line per item, all at once."""
    missing = [f"{path}: task field <numeric name=\"pirem.{k}\"> is missing; add it to <custom>"
               for k in tasks.REQUIRED_NUMERIC if f"pirem.{k}" not in custom]
    if "pirem.success" not in custom:
        missing.append(f"{path}: task field <text name=\"pirem.success\"> is missing; add it to <custom>, "
                       f"e.g. data=\"{model.state_names[0]}:0.2\"")
    if mj.ncam < 1:
        missing.append(f"{path}: the model has no camera (videos and pirem.envs render through one); "
                       f"add e.g. <camera name=\"side\" pos=\"0 -4 1\" xyaxes=\"1 0 0 0 0 1\"/> to <worldbody>")
    for a in range(mj.nu):
        if not mj.actuator_ctrllimited[a]:
            aname = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"#{a}"
            missing.append(f"{path}: actuator '{aname}' has no ctrlrange; add ctrlrange=\"-5 5\" (u_max)")
    for j in model.joints:
        if mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, j) < 0:
            missing.append(f"{path}: approximate model '{name}' needs a joint named '{j}'; name the "
                           f"{'slide' if j in model.slide_joints else 'hinge'} joint it reads \"{j}\"")
    if missing:
        raise UserError("\n".join(missing))


def _state_map(mj, model, name: str, path: str):
    """Where each state coordinate lives in MuJoCo: positions' and velocities' indices in x and
    addresses in qpos / qvel, and which coordinates are hinge angles."""
    pos_idx, pos_adr, vel_idx, vel_adr, angle_idx = [], [], [], [], []
    for i, (j, kind) in enumerate(model.coords):
        jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, j)
        if int(mj.jnt_type[jid]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            raise UserError(f"{path}: joint '{j}' must be a hinge or a slide for model '{name}'")
        if kind == "pos":
            pos_idx.append(i)
            pos_adr.append(mj.jnt_qposadr[jid])
            if int(mj.jnt_type[jid]) == int(mujoco.mjtJoint.mjJNT_HINGE):
                angle_idx.append(i)
        else:
            vel_idx.append(i)
            vel_adr.append(mj.jnt_dofadr[jid])
    return pos_idx, pos_adr, vel_idx, vel_adr, angle_idx


def without_unmodeled(plant: Plant) -> mujoco.MjModel:
    """A copy of the plant's MjModel with the elements named in pirem.unmodeled made
    inert (pirem.derived.without): what the approximate model assumes."""
    text = custom_fields(plant.model).get("pirem.unmodeled", "")
    return derived_models.without(plant.model, derived_models.parse_marks(plant.model, text, plant.path))


def advance(mj: mujoco.MjModel, data: mujoco.MjData, u, n_sub: int,
            applied: Callable | None = None, qpos: list | None = None) -> None:
    """The one MuJoCo stepping function: hold the controls u (n_u,) for n_sub MJCF timesteps.
    ``applied(data) -> (nv,)``, if given, sets qfrc_applied before every step (for physics
    MJCF cannot express, or extra generalized forces on an approximate model); ``qpos``, if
    given, gets a copy of qpos after every step (for videos)."""
    data.ctrl[:] = u
    for _ in range(n_sub):
        if applied is not None:
            data.qfrc_applied[:] = applied(data)
        mujoco.mj_step(mj, data)
        if qpos is not None:
            qpos.append(data.qpos.copy())


class Simulation:
    """The MJCF plant as a real system (:class:`pirem.episode.System`): MuJoCo stepped
    ``n_substeps`` timesteps per control period, its states exact, qpos traced at every step.
    ``model``: another MjModel with the same joints (an approximate model derived from the
    plant); ``applied``: see :func:`advance`."""

    exact = True

    def __init__(self, plant: Plant, model: mujoco.MjModel | None = None, applied: Callable | None = None):
        self.plant, self.mj, self.applied = plant, plant.model if model is None else model, applied
        self.data, self.qpos = mujoco.MjData(self.mj), []

    def reset(self, x0: np.ndarray) -> np.ndarray:
        mujoco.mj_resetData(self.mj, self.data)
        self.plant.set_state(self.data, x0)
        mujoco.mj_forward(self.mj, self.data)
        self.qpos = [self.data.qpos.copy()]
        return self.plant.state(self.data)

    def step(self, u: np.ndarray) -> tuple[np.ndarray, float]:
        advance(self.mj, self.data, u, self.plant.n_substeps, self.applied, self.qpos)
        return self.plant.state(self.data), float(self.data.time)

    def stop(self) -> None:
        self.data.ctrl[:] = 0.0

    def trace(self) -> np.ndarray:
        return np.array(self.qpos)


def rollout(plant: Plant, policy: Callable[[np.ndarray], np.ndarray], rng: np.random.Generator,
            x0: np.ndarray | None = None, noise: bool = True, model: mujoco.MjModel | None = None,
            applied: Callable | None = None, horizon: int | None = None) -> Trajectory:
    """Run ``policy`` (measured state -> controls (n_u,)) on the MuJoCo plant (or ``model``, with
    ``applied`` forces: :class:`Simulation`) for ``horizon`` control steps (default: the
    task's), as :func:`pirem.episode.run` runs any real system: the controller sees x + w,
    w ~ N(0, diag(noise_std^2)), holds u for ctrl_dt, and a diverged state ends the rollout."""
    return episode.run(Simulation(plant, model, applied), plant.task, plant.state_names, policy, rng,
                       plant.horizon if horizon is None else horizon, x0, noise)


def succeeded(plant: Plant, traj: Trajectory) -> bool:
    """The success rule (:func:`goal_miss`) on a rollout that ran to its end."""
    return traj.status == "ok" and goal_miss(plant, traj.t, traj.x_true) is None


def success_window_s(plant: Plant) -> float:
    """The success rule's window: the last 1 s of a rollout (0.5 s for horizons of 2 s or less)."""
    return 0.5 if plant.task.horizon_s <= 2.0 + 1e-9 else 1.0


def describe_task(plant: Plant) -> list[str]:
    """The task as a run reads it, for the log's first line: every coordinate's start and goal,
    in the state's order, and the success rule; then a note for each goal that contradicts the
    rule (a velocity that would carry a held coordinate out of its band within the window:
    most often a goal written in another order than the state's)."""
    t, names, w = plant.task, plant.state_names, success_window_s(plant)
    coords = ", ".join(f"{n} {t.start[i]:.4g} -> {t.goal[i]:.4g}" for i, n in enumerate(names))
    held = " and ".join(f"{c} within {tol:g}" for c, tol in t.success_tol.items())
    bounds = "".join(f"; pi^a's search keeps {c} within +-{b:g}" for c, b in t.pia_bounds.items())
    lines = [f"task: {coords}; success: {held} of the goal over the last {w:g} s of {t.horizon_s:g} s "
             f"(control every {t.ctrl_dt:g} s){bounds}"]
    for c, tol in t.success_tol.items():
        vel = f"{c}_dot"
        if vel in names and abs(t.goal[names.index(vel)]) * w > 2 * tol:
            lines.append(f"note: the goal's {vel} is {t.goal[names.index(vel)]:.4g}, which would carry {c} out of its "
                         f"band of {tol:g} within {w:g} s; is pirem.goal in the state's order ({', '.join(names)})?")
    return lines


def goal_miss(plant: Plant, t: np.ndarray, x: np.ndarray) -> str | None:
    """None when the states x (at times t) meet the success rule: over the last 1 s (0.5 s for
    horizons of 2 s or less) every coordinate named in pirem.success stays within its tolerance
    of the goal (angles compared modulo 2 pi, so theta_g = pi and -pi are the same); else how
    the first such coordinate misses."""
    window = success_window_s(plant)
    last = t >= t[-1] - window - 1e-9
    for coord, tol in plant.task.success_tol.items():
        i = plant.state_names.index(coord)
        err = x[last, i] - plant.task.goal[i]
        if i in plant.angle_idx:
            err = (err + np.pi) % (2 * np.pi) - np.pi
        if np.any(np.abs(err) > tol):
            return f"{coord} strays {np.max(np.abs(err)):.3g} from the goal in the last {window:g} s (within {tol:g})"
    return None
