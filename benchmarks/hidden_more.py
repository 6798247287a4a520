"""More concealed physics for the blind suite (issue 20): MJCF approximate models, several joints
and actuators, wrong constants, one short closed-loop recording, out-of-vocabulary mismatches.

A :class:`Case` is what the diagnosis is run on (``approx``: its ``--approx``), what was hidden
(``truth``: (kind, joint, params, extra) with ``extra`` the actuator or the constant's name) and
how its recordings are made. Categories:

==============  =================================================================================
``mjcf``        ``models/robots/arm2.xml`` (a plain model, two joints, two motors) or
                ``models/arm_friction.xml``'s derived model as the approximate model; one hidden
                effect in the MjModel's arrays: dry friction, damping, a spring, a motor's gear,
                a body's mass (inertia scaled with it)
``multi``       arm2 with two effects on different joints (one of them possibly a motor's gear)
``parameter``   an analytic plant with a wrong constant: a payload at the pendulum's or the pole's
                centre of mass (``m``, ``m_p``: mass without inertia), or a heavier cart (``m_c``)
``single``      one 4 s closed-loop recording to fit (an energy-pumping feedback u = a u_max
                sign(q_dot) on the actuated joint), another to score; one effect
``deadzone``    an analytic plant's motor with a dead band: |u| <= w does nothing, beyond it u - sign(u) w
``delay``       the control reaches an analytic plant's motor 5-60 ms late (a quarter of the 20 ms
                sample to three samples)
``null``        nothing hidden (arm2 or an analytic plant): no effect may be reported
``oov``         out of the vocabulary: a cogging force, A sin(2 pi q / P) on the actuated joint (P 0.4-0.8
                rad or 0.05-0.1 m); no effect may be named (the mismatch stays flagged, unexplained)
``servo``       ``models/robots/arm6_servo.xml`` (six position servos) from 4 x 6 s recordings, one hidden:
                a command latency of 10-40 ms on one or two servos, a servo's command gain (0.6-0.85 or
                1.15-1.4), extra damping or dry friction on a joint
``servo_two``   arm6_servo with two at once on different joints (a latency and a joint effect, or two)
``periodic``    an analytic plant with a disturbance torque A sin(2 pi f t + phi) on the actuated joint (A
                8-15 % of u_max, f 0.2-0.8 Hz): outside the vocabulary; nothing may be named and the
                residual analysis must flag the joint
``columns``     ``mjcf``'s arm2 draws with two extra columns in every recording (a measured torque, a second
                clock): ignored and listed, the hidden effect still found
``equivalent``  an analytic plant's actuated joint with extra damping, recorded under a pure velocity
                feedback u = -K q_dot (K 0.3-0.8 u_max s/rad): damping and the motor's gain move the
                data alike; the damping must be the finding or listed beside it as equivalent
``still``       arm6_servo with its last wrist servo held at 0 (its command constant, the joint barely
                moving), one hidden joint effect on j1-j3: found, and the held-out metric not swamped
                by the still joint's tiny spread
==============  =================================================================================
"""
from __future__ import annotations

import os
from typing import Callable, NamedTuple

import hidden  # benchmarks/hidden.py
import mujoco
import numpy as np

from pirem import plant as plants, record, recordings
from pirem.effects import set_param

ROOT = hidden.ROOT
ARM2 = os.path.join(ROOT, "models", "robots", "arm2.xml")
ARM_FRICTION = os.path.join(ROOT, "models", "arm_friction.xml")
ARM6 = os.path.join(ROOT, "models", "robots", "arm6_servo.xml")
CATEGORIES = ("mjcf", "multi", "parameter", "deadzone", "delay", "single", "null", "oov",
              "servo", "servo_two", "periodic", "columns", "equivalent", "still")


class Case(NamedTuple):
    category: str
    approx: str                  # --approx
    truth: tuple                 # of (kind, joint, params, extra)
    write: Callable              # (workdir, seed) -> (train dir, test dir)

    def describe(self) -> str:
        if not self.truth:
            return f"[{self.category}] {os.path.basename(self.approx)}: nothing hidden the vocabulary names"
        parts = [f"{k}{' ' + x if x else ''} on {j} ({', '.join(f'{a} {v:.3g}' for a, v in p.items())})"
                 for k, j, p, x in self.truth]
        return f"[{self.category}] {os.path.basename(self.approx)}: " + " + ".join(parts)


# --- MJCF approximate models ------------------------------------------------------------------

ARM2_EFFECTS = {   # kind -> joint -> parameter ranges
    "coulomb_friction": {"shoulder": {"force": (0.1, 0.4)}, "elbow": {"force": (0.05, 0.2)}},
    "viscous_damping": {"shoulder": {"coefficient": (0.1, 0.4)}, "elbow": {"coefficient": (0.05, 0.2)}},
    "spring": {"shoulder": {"stiffness": (1.0, 4.0), "rest_position": (-0.3, 0.3)},
               "elbow": {"stiffness": (0.5, 2.0), "rest_position": (-0.3, 0.3)}},
    "actuator_gain": {"shoulder": {"gain": (0.6, 0.85)}, "elbow": {"gain": (0.6, 0.85)}},
    "parameter": {"shoulder": {"value": (1.3, 1.8)}, "elbow": {"value": (0.8, 1.1)}},
}
ARM2_BODY = {"shoulder": ("upper", 1.0), "elbow": ("fore", 0.6)}
ARM2_MOTOR = {"shoulder": "shoulder_motor", "elbow": "elbow_motor"}


def _draw_params(rng, ranges: dict) -> dict:
    p = {k: float(rng.uniform(*r)) for k, r in ranges.items()}
    if "gain" in p and rng.random() < 0.5:
        p["gain"] = 2.0 - p["gain"]
    return p


def _arm2_effect(rng, joint: str, kind: str):
    p = _draw_params(rng, ARM2_EFFECTS[kind][joint])
    if kind == "parameter":
        body, nominal = ARM2_BODY[joint]
        return kind, joint, {"value": p["value"], "nominal": nominal}, f"{body}.mass"
    return kind, joint, p, ARM2_MOTOR[joint] if kind == "actuator_gain" else ""


def _put(mj: mujoco.MjModel, truth) -> mujoco.MjModel:
    """The hidden effects in a copy of the MjModel's arrays."""
    mj = mj.__copy__()
    for kind, joint, p, extra in truth:
        jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, joint)
        dof = mj.jnt_dofadr[jid]
        if kind == "coulomb_friction":
            mj.dof_frictionloss[dof] += p["force"]
        elif kind == "viscous_damping":
            mj.dof_damping[dof] += p["coefficient"]
        elif kind == "spring":
            mj.jnt_stiffness[jid] = p["stiffness"]
            mj.qpos_spring[mj.jnt_qposadr[jid]] = p["rest_position"]
        elif kind == "actuator_gain":
            a = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_ACTUATOR, extra) if extra else 0
            mj.actuator_gear[a, 0] *= p["gain"]
        elif kind == "parameter":
            set_param(mj, extra, p["value"])
        else:
            raise KeyError(kind)
    return mj


def _arm2_case(category: str, truth) -> Case:
    real = _put(mujoco.MjModel.from_xml_path(ARM2), truth)

    def write(work, seed):
        tr, te = os.path.join(work, "train"), os.path.join(work, "test")
        record.record_model(ARM2, tr, n=8, seconds=10, noise=0.002, seed=seed, mj=real)
        record.record_model(ARM2, te, n=4, seconds=10, noise=0.002, seed=seed + 1_000_003, mj=real, prefix="test")
        return tr, te

    return Case(category, ARM2, tuple(truth), write)


def _arm_friction_case(rng) -> Case:
    """arm_friction's derived model (its friction left out) with the friction back, and maybe more."""
    p = plants.load(ARM_FRICTION)
    kind = str(rng.choice(["coulomb_friction", "viscous_damping", "actuator_gain"]))
    params = {"coulomb_friction": {"force": float(rng.uniform(0.2, 0.6))},
              "viscous_damping": {"coefficient": float(rng.uniform(0.1, 0.4))},
              "actuator_gain": _draw_params(rng, {"gain": (0.6, 0.85)})}[kind]
    truth = ((kind, "shoulder", params, "motor" if kind == "actuator_gain" else ""),)
    real = _put(p.derived, truth)

    def write(work, seed):
        tr, te = os.path.join(work, "train"), os.path.join(work, "test")
        record.record(p, tr, n=8, seconds=10, seed=seed, mj=real)
        record.record(p, te, n=4, seconds=10, seed=seed + 1_000_003, mj=real, prefix="test")
        return tr, te

    return Case("mjcf", ARM_FRICTION, truth, write)


# --- analytic plants: a wrong constant, one closed-loop recording, out of the vocabulary -------

def _analytic_case(category: str, base: str, real_fn, truth, single: bool = False) -> Case:
    pl = hidden.base_plant(base)
    mj, applied = real_fn(plants.without_unmodeled(pl))

    def write(work, seed):
        tr, te = os.path.join(work, "train"), os.path.join(work, "test")
        if single:
            _closed_loop_recording(pl, tr, seed, mj, applied)
            _closed_loop_recording(pl, te, seed + 1_000_003, mj, applied)
        else:
            record.record(pl, tr, n=8, seconds=10, seed=seed, mj=mj, applied=applied, amplitude=0.4)
            record.record(pl, te, n=4, seconds=10, seed=seed + 1_000_003, mj=mj, applied=applied,
                          amplitude=0.4, prefix="test")
        return tr, te

    return Case(category, base, tuple(truth), write)


def _closed_loop_recording(pl: plants.Plant, out: str, seed: int, mj, applied, seconds: float = 4.0) -> None:
    """One recording of a noisy energy-pumping feedback, u = a u_max sign(q_dot) of the actuated
    joint (a in [0.4, 0.6]) plus a piecewise-constant random part (+-0.4 u_max; without it u is a
    multiple of sign(q_dot), so dry friction and a gain are the same regressor and no data can
    tell them apart), at the plant's control period, from the plant's start perturbed."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0.4, 0.6)
    v = pl.state_names.index(pl.approx.velocity_of(pl.approx.actuated))
    x0 = record.random_start(pl, rng)
    dt = pl.task.ctrl_dt
    n = int(round(seconds / dt))
    dither = record.excitation(rng, n + 1, dt, 0.4 * float(pl.task.u_max[0]))
    k = iter(range(n + 1))
    t, _, xm, u = record.simulate(pl, x0, lambda x: a * float(pl.task.u_max[0]) * np.sign(x[v] + 1e-3) + dither[next(k)],
                                  n, dt, mj=mj, applied=applied, noise_std=pl.task.noise_std, rng=rng)
    os.makedirs(out, exist_ok=True)
    recordings.write_csv(os.path.join(out, "rollout.csv"), t, xm, u, pl.state_names)


def _payload(body_joint: str, mass: float):
    """A payload at a body's centre of mass: its mass grows, its inertia about the centre does not."""
    def real(mj):
        jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, body_joint)
        mj.body_mass[mj.jnt_bodyid[jid]] = mass
        return mj, None
    return real


def _parameter_case(rng) -> Case:
    base = str(rng.choice(["pendulum", "cartpole"]))
    pl = hidden.base_plant(base)
    if base == "pendulum":
        name, joint = "m", "hinge"
    else:
        name, joint = str(rng.choice(["m_p", "m_c"])), ("hinge" if rng.random() < 0.5 else "slider")
        joint = "hinge" if name == "m_p" else "slider"
    nominal = float(pl.approx_params[name])
    value = nominal * float(rng.uniform(1.25, 1.6))
    return _analytic_case("parameter", base, _payload(joint, value),
                          [("parameter", joint, {"value": value, "nominal": nominal}, name)])


def _single_case(rng) -> Case:
    base = str(rng.choice(["pendulum", "cartpole"]))
    joint = "hinge" if base == "pendulum" else str(rng.choice(["slider", "hinge"]))
    kinds = [k for k in hidden.RANGES[(base, joint)] if k not in ("unilateral_spring", "quadratic_drag")]
    kind = str(rng.choice(kinds))
    d = hidden.Draw(base, (hidden.Hidden(kind, joint, _draw_params(rng, hidden.RANGES[(base, joint)][kind])),))
    if kind == "constant_force" and rng.random() < 0.5:
        d = d._replace(effects=(d.effects[0]._replace(params={"force": -d.effects[0].params["force"]}),))
    truth = [(h.kind, h.joint, h.params, "") for h in d.effects]
    pl = hidden.base_plant(base)
    return _analytic_case("single", base, lambda mj: hidden.apply(pl, d.effects), truth, single=True)


def _deadzone_case(rng) -> Case:
    base = str(rng.choice(["pendulum", "cartpole"]))
    pl = hidden.base_plant(base)
    width = float(rng.uniform(0.1, 0.25)) * float(pl.task.u_max[0])
    act_dof = None

    def real(mj):
        nonlocal act_dof
        jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, pl.approx.actuated)
        act_dof = mj.jnt_dofadr[jid]
        gear = float(mj.actuator_gear[0, 0])

        def applied(data):   # the motor's dead band: cancel |u| <= width, shift the rest by it
            q = np.zeros(mj.nv)
            q[act_dof] = -gear * float(np.clip(data.ctrl[0], -width, width))
            return q
        return mj, applied

    return _analytic_case("deadzone", base, real, [("deadzone", pl.approx.actuated, {"width": width}, "")])


def _delay_case(rng, samples: tuple[float, float] = (0.25, 3.0)) -> Case:
    """The control reaches the motor tau late: at time t the motor gives the command that was
    current at t - tau (the first command before the recording began), an applied force of the
    difference from the current one, per physics step. tau: a whole number of physics steps,
    ``samples`` (a quarter to three of the 20 ms sample periods by default)."""
    base = str(rng.choice(["pendulum", "cartpole"]))
    pl = hidden.base_plant(base)
    ts, period = pl.sim_dt, 0.02   # record.record's default sample period
    tau = ts * int(rng.integers(max(1, round(samples[0] * period / ts)), round(samples[1] * period / ts) + 1))

    def real(mj):
        dof = mj.jnt_dofadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, pl.approx.actuated)]
        gear = float(mj.actuator_gear[0, 0])
        s = {"changes": [], "last": -1.0}   # (time, command) at every change of the command

        def applied(d):
            u = float(d.ctrl[0])
            if d.time < s["last"] or not s["changes"]:     # a new recording: held before it began
                s["changes"] = [(-np.inf, u)]
            if u != s["changes"][-1][1]:
                s["changes"].append((d.time, u))
            s["last"] = d.time
            late = [c for t, c in s["changes"] if t <= d.time - tau + 1e-12][-1]
            q = np.zeros(mj.nv)
            q[dof] = gear * (late - u)
            return q
        return mj, applied

    return _analytic_case("delay", base, real, [("actuator_delay", pl.approx.actuated, {"delay_s": tau}, "")])


def _oov_case(rng) -> Case:
    """A cogging force on the actuated joint, A sin(2 pi q / P): no effect of the vocabulary."""
    base = str(rng.choice(["pendulum", "cartpole"]))
    pl = hidden.base_plant(base)
    slide = pl.approx.actuated in pl.approx.slide_joints
    period = float(rng.uniform(0.05, 0.1) if slide else rng.uniform(0.4, 0.8))
    amp = float(rng.uniform(0.1, 0.2)) * float(pl.task.u_max[0])

    def real(mj):
        jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, pl.approx.actuated)
        dof, qadr = mj.jnt_dofadr[jid], mj.jnt_qposadr[jid]

        def applied(d):
            q = np.zeros(mj.nv)
            q[dof] = amp * np.sin(2 * np.pi * d.qpos[qadr] / period)
            return q
        return mj, applied

    return _analytic_case("oov", base, real, [])


ARM6_JOINTS = ("j1", "j2", "j3", "j4", "j5", "j6")
ARM6_RANGES = {"viscous_damping": {"coefficient": (0.3, 1.0)}, "coulomb_friction": {"force": (0.3, 1.0)}}


def _arm6_effect(rng, joint: str, kind: str):
    """One hidden effect of the servo arm: (kind, joint, params, actuator)."""
    act = "a" + joint[1:]
    if kind == "actuator_delay":
        return kind, joint, {"delay_s": 0.002 * int(rng.integers(5, 21))}, act
    if kind == "actuator_gain":
        return kind, joint, _draw_params(rng, {"gain": (0.6, 0.85)}), act
    scale = 1.0 if joint in ("j1", "j2", "j3") else 0.3   # the wrist's links are lighter
    p = {k: scale * float(rng.uniform(*r)) for k, r in ARM6_RANGES[kind].items()}
    return kind, joint, p, ""


def _delayed(truth):
    """record_model's command path of the servo arm's hidden latencies (record.late_commands)."""
    late = {int(x[1:]) - 1: p["delay_s"] for k, j, p, x in truth if k == "actuator_delay"}
    return (lambda: record.late_commands(late)) if late else (lambda: None)


def _arm6_case(category: str, truth) -> Case:
    mj = mujoco.MjModel.from_xml_path(ARM6)
    for kind, joint, p, extra in truth:
        dof = mj.jnt_dofadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, joint)]
        if kind == "viscous_damping":
            mj.dof_damping[dof] += p["coefficient"]
        elif kind == "coulomb_friction":
            mj.dof_frictionloss[dof] += p["force"]
        elif kind == "actuator_gain":   # the command path's gain: gainprm only, the servo's feedback kept
            mj.actuator_gainprm[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_ACTUATOR, extra), 0] *= p["gain"]
    make = _delayed(truth)
    if category == "still":
        def make():
            def command(t, u):
                c = u.copy()
                c[5] = 0.0
                return c
            return command

    def write(work, seed):
        tr, te = os.path.join(work, "train"), os.path.join(work, "test")
        record.record_model(ARM6, tr, n=4, seconds=6, noise=0.002, seed=seed, mj=mj, command=make())
        record.record_model(ARM6, te, n=2, seconds=6, noise=0.002, seed=seed + 1_000_003, mj=mj, prefix="test",
                            command=make())
        return tr, te

    return Case(category, ARM6, tuple(truth), write)


def _servo_case(rng, n_effects: int) -> Case:
    kinds = ["actuator_delay", "actuator_gain", "viscous_damping", "coulomb_friction"]
    joints = rng.choice(ARM6_JOINTS[:4], size=n_effects, replace=False)
    truth = [_arm6_effect(rng, str(j), str(rng.choice(kinds))) for j in joints]
    if n_effects == 1 and truth[0][0] == "actuator_delay" and rng.random() < 0.5:   # two late servos
        other = str(rng.choice([j for j in ARM6_JOINTS[:3] if j != truth[0][1]]))
        truth.append(("actuator_delay", other, dict(truth[0][2]), "a" + other[1:]))
    return _arm6_case("servo" if n_effects == 1 else "servo_two", truth)


def _periodic_case(rng) -> Case:
    """A disturbance torque periodic in time on the actuated joint: no effect of the vocabulary."""
    base = str(rng.choice(["pendulum", "cartpole"]))
    pl = hidden.base_plant(base)
    amp = float(rng.uniform(0.08, 0.15)) * float(pl.task.u_max[0])
    freq, phase = float(rng.uniform(0.2, 0.8)), float(rng.uniform(0, 2 * np.pi))

    def real(mj):
        dof = mj.jnt_dofadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, pl.approx.actuated)]

        def applied(d):
            q = np.zeros(mj.nv)
            q[dof] = amp * np.sin(2 * np.pi * freq * d.time + phase)
            return q
        return mj, applied

    return _analytic_case("periodic", base, real, [])


def _rewrite(dirs, edit) -> None:
    """Every recording in the directories, its lines passed through ``edit(lines, file name)``."""
    for d in dirs:
        for f in sorted(os.listdir(d)):
            path = os.path.join(d, f)
            with open(path) as fh:
                lines = fh.read().splitlines()
            with open(path, "w") as fh:
                fh.write("\n".join(edit(lines, f)) + "\n")


def _with_columns(case: Case) -> Case:
    """The case's recordings with a measured torque and a second clock added to every file."""
    def write(work, seed):
        def edit(lines, f):
            rng = np.random.default_rng(seed + len(f))
            return [lines[0] + ",tau_measured,t_other_clock"] + [
                f"{row},{rng.normal():.6f},{1e9 + 0.5 * k:.3f}" for k, row in enumerate(lines[1:])]
        dirs = case.write(work, seed)
        _rewrite(dirs, edit)
        return dirs

    return case._replace(category="columns", write=write)


def _equivalent_case(rng) -> Case:
    """Extra damping on the pendulum under a velocity feedback: the recordings cannot tell it
    from a motor gain. From large swings (1.5-2.5 rad), 5 s each, u = -K q_dot, K 0.4-0.8 N m s/rad."""
    pl = hidden.base_plant("pendulum")
    joint = pl.approx.actuated
    c = float(rng.uniform(0.08, 0.3))
    gain = float(rng.uniform(0.4, 0.8))
    d = hidden.Draw("pendulum", (hidden.Hidden("viscous_damping", joint, {"coefficient": c}),))
    mj, applied = hidden.apply(pl, d.effects)
    v = pl.state_names.index(pl.approx.velocity_of(joint))
    q = pl.state_names.index(pl.approx.position_of(joint))

    def one(out, seed, n):
        rng_ = np.random.default_rng(seed)
        os.makedirs(out, exist_ok=True)
        for i in range(n):
            x0 = np.zeros(len(pl.state_names))
            x0[q], x0[v] = rng_.uniform(1.5, 2.5) * rng_.choice([-1, 1]), rng_.normal()
            t, _, xm, u = record.simulate(pl, x0, lambda x: -gain * x[v], 250, 0.02, mj=mj, applied=applied,
                                          noise_std=pl.task.noise_std, rng=rng_)
            recordings.write_csv(os.path.join(out, f"r{i}.csv"), t, xm, u, pl.state_names)

    def write(work, seed):
        tr, te = os.path.join(work, "train"), os.path.join(work, "test")
        one(tr, seed, 4)
        one(te, seed + 1_000_003, 2)
        return tr, te

    return Case("equivalent", "pendulum", (("viscous_damping", joint, {"coefficient": c}, ""),), write)


def _still_case(rng) -> Case:
    """arm6_servo with the j6 servo held at 0, one joint effect on j1-j3."""
    joint = str(rng.choice(ARM6_JOINTS[:3]))
    truth = [_arm6_effect(rng, joint, str(rng.choice(["viscous_damping", "coulomb_friction"])))]
    case = _arm6_case("still", truth)

    def write(work, seed):   # the wrist's servo held at 0, its command column 0 too
        def edit(lines, f):
            a6 = lines[0].split(",").index("u_a6")
            return [lines[0]] + [",".join("0" if k == a6 else v for k, v in enumerate(r.split(",")))
                                 for r in lines[1:]]
        dirs = case.write(work, seed)
        _rewrite(dirs, edit)
        return dirs

    return case._replace(write=write)


def draw(category: str, rng: np.random.Generator) -> Case:
    if category == "equivalent":
        return _equivalent_case(rng)
    if category == "still":
        return _still_case(rng)
    if category == "servo":
        return _servo_case(rng, 1)
    if category == "servo_two":
        return _servo_case(rng, 2)
    if category == "periodic":
        return _periodic_case(rng)
    if category == "columns":
        joint = str(rng.choice(["shoulder", "elbow"]))
        return _with_columns(_arm2_case("mjcf", [_arm2_effect(rng, joint, str(rng.choice(list(ARM2_EFFECTS))))]))
    if category == "mjcf":
        if rng.random() < 0.3:
            return _arm_friction_case(rng)
        joint = str(rng.choice(["shoulder", "elbow"]))
        return _arm2_case("mjcf", [_arm2_effect(rng, joint, str(rng.choice(list(ARM2_EFFECTS))))])
    if category == "multi":
        kinds = [k for k in ARM2_EFFECTS if k != "spring"]
        a, b = rng.choice(kinds, size=2, replace=True)
        return _arm2_case("multi", [_arm2_effect(rng, "shoulder", str(a)), _arm2_effect(rng, "elbow", str(b))])
    if category == "parameter":
        return _parameter_case(rng)
    if category == "single":
        return _single_case(rng)
    if category == "null":
        if rng.random() < 0.5:
            return _arm2_case("null", [])
        base = str(rng.choice(["pendulum", "cartpole"]))
        return _analytic_case("null", base, lambda mj: (mj, None), [])
    if category == "deadzone":
        return _deadzone_case(rng)
    if category == "delay":
        return _delay_case(rng)
    if category == "oov":
        return _oov_case(rng)
    raise KeyError(category)


# --- scoring ----------------------------------------------------------------------------------

def _close(key: str, true: float, est, nominal: float | None = None) -> bool:
    if est is None:
        return False
    if key == "rest_position":
        return abs(est - true) <= max(0.25 * abs(true), 0.05)
    if key == "gain":
        return abs(est - true) <= 0.25 * abs(true - 1.0)
    if key == "value" and nominal is not None:
        return abs(est - true) <= 0.25 * abs(true - nominal)
    return abs(est - true) <= 0.25 * abs(true)


def score(case: Case, report: dict, floor: float | None = None) -> dict:
    """ok: every hidden effect found among the first len(truth) on its joint (and actuator), a
    constant by its name (its ``joint`` is only the joint it moves most), its parameters within 25 % (of the deviation, for a gain or a constant), the
    held-out error above the truth's (``floor``, hidden.heldout_ok) at least halved; for null and oov cases, nothing named."""
    found, why = report["effects"], []
    if not case.truth:
        if found:
            why.append(f"named {found[0]['effect']} on {found[0]['joint']} where the vocabulary has nothing")
        if case.category == "oov" and not (report["unexplained"] or report["mismatch"]):
            why.append("the mismatch was not flagged")
        tests = [u for u in report["unexplained"] if u.get("test") == "ljung_box"]
        if case.category == "null" and tests:
            why.append(f"residual analysis flagged {tests[0]['coordinate']} where nothing is hidden")
        if case.category == "periodic" and not tests:
            why.append("the residual analysis did not flag the periodic disturbance")
        return {"ok": not why, "why": why, "category": case.category}
    # a finding names its effect, or an equivalent explanation the report lists beside it
    top = [a for e in found[:len(case.truth)] for a in (e, *e.get("alternatives", []))]
    for kind, joint, p, extra in case.truth:
        match = [e for e in top if e["effect"] == kind and
                 (e["params"].get("name") == extra if kind == "parameter" else e["joint"] == joint) and
                 (kind not in ("actuator_gain", "actuator_delay") or not extra or e.get("actuator") == extra)]
        if not match:
            got = ", ".join(f"{e['effect']} on {e['joint']}" for e in top) or "nothing"
            why.append(f"{kind} {extra} on {joint} not among the first {len(case.truth)} (got {got})")
            continue
        e = match[0]
        for key, v in p.items():
            if key == "nominal":
                continue
            if not _close(key, v, e["params"].get(key), p.get("nominal")):
                why.append(f"{kind} {key}: {e['params'].get(key)} vs true {v}")
    # a delay of a fraction of a sample moves predictions little (at most the force step over tau): 20 % there
    need = 1.25 if case.category == "delay" else 2.0
    if case.category == "columns" and report.get("columns", {}).get("ignored") != ["t_other_clock", "tau_measured"]:
        why.append(f"extra columns not listed as ignored: {report.get('columns')}")
    ok, msg = hidden.heldout_ok(report["fit"], floor, need)
    if not ok:
        why.append(msg)
    return {"ok": not why, "why": why, "category": case.category}


def coverage(case: Case, report: dict) -> tuple[int, int]:
    hit = tot = 0
    for kind, joint, p, extra in case.truth:
        for e in report["effects"]:
            if e["effect"] == kind and (e["params"].get("name") == extra if kind == "parameter" else e["joint"] == joint):
                for key, v in p.items():
                    iv = e["interval_95"].get(key)
                    if iv is not None and key != "nominal":
                        tot += 1
                        hit += int(iv[0] <= v <= iv[1])
                break
    return hit, tot
