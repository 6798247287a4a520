"""MuJoCo's actuators as they are: which law each follows, its control's unit, its moments,
and whether the diagnosis can represent it.

MuJoCo's actuator force is gain(l, l_dot) * c + bias(l, l_dot) after its dynamics filter
(``dyntype``), with c the ctrl clamped to ``ctrlrange``, l the transmission's length and the
force clamped to ``forcerange``; its generalized force is the moment (gear, tendon or site
Jacobian) times it. The diagnosis hands ctrl to MuJoCo, so every law is simulated exactly;
this module names the law for reports and MJCF changes (a servo's gain is not a gear).
"""
from __future__ import annotations

from typing import NamedTuple

import mujoco
import numpy as np

from pirem.errors import UserError


class Actuator(NamedTuple):
    """What an MJCF change of one actuator needs: its name, law (``motor``, ``position``,
    ``velocity`` or ``general``: :func:`actuator_of`), gear and gain and bias parameters."""

    name: str
    law: str
    gear: float
    gainprm: tuple
    biasprm: tuple


def actuator_of(mj, a: int) -> Actuator:
    """An MjModel actuator's law, read from its gain and bias: a motor (no bias, unit gain), a
    position servo (bias -kp q), a velocity servo (bias -kv q_dot), else general."""
    gain = tuple(float(v) for v in mj.actuator_gainprm[a, :3])
    bias = tuple(float(v) for v in mj.actuator_biasprm[a, :3])
    affine = int(mj.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_AFFINE)
    if int(mj.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_NONE) and gain == (1.0, 0.0, 0.0):
        law = "motor"
    elif affine and gain[0] and abs(bias[1] + gain[0]) <= 1e-9 * abs(gain[0]):
        law = "position"
    elif affine and gain[0] and bias[1] == 0.0 and abs(bias[2] + gain[0]) <= 1e-9 * abs(gain[0]):
        law = "velocity"
    else:
        law = "general"
    return Actuator(mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or "", law,
                    float(mj.actuator_gear[a, 0]), gain, bias)



def actuator_moments(mj: mujoco.MjModel) -> np.ndarray:
    """(n_actuators, nv) the generalized force of a unit actuator force at qpos0."""
    data = mujoco.MjData(mj)
    mujoco.mj_forward(mj, data)
    out = np.zeros((mj.nu, mj.nv))
    for a in range(mj.nu):
        for i in range(int(data.moment_rownnz[a])):
            k = int(data.moment_rowadr[a]) + i
            out[a, int(data.moment_colind[k])] = data.actuator_moment[k]
    return out


def control_unit(act: Actuator, slide: bool) -> str:
    """The unit of an actuator's ctrl: a position servo's target (rad or m), a velocity servo's
    (rad/s or m/s), a motor's force per unit gear, else 'ctrl'."""
    q, f = ("m", "N") if slide else ("rad", "N m")
    if act.law == "position":
        return q
    if act.law == "velocity":
        return f"{q}/s"
    if act.law == "motor":
        return f if act.gear == 1.0 else f"{f} / {act.gear:g} (its gear)"
    return "ctrl"


def control_label(model):
    """u (a float or (n_u,)) -> its label in the actuators' units, ``u = ...`` with one entry per
    actuator: a motor's force (its ctrl times gear and gain, the ctrl beside it when they differ),
    a servo's target, else the bare ctrl."""
    parts = [_actuator_label(model, a) for a in range(model.nu)]
    return lambda u: "u = " + ", ".join(p(v) for p, v in zip(parts, np.ravel(u)))


def _actuator_label(model, a: int):
    act = actuator_of(model, a)
    joint = int(model.actuator_trnid[a, 0])
    on_joint = int(model.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT)
    slide = on_joint and int(model.jnt_type[joint]) == int(mujoco.mjtJoint.mjJNT_SLIDE)
    if on_joint and (act.law == "motor" or (act.law == "general" and not any(act.biasprm))):
        g = act.gear * act.gainprm[0]
        unit = "N" if slide else "N m"
        return (lambda u: f"{u:+6.2f} {unit}") if g == 1.0 else (lambda u: f"{u:+6.2f} -> {g * u:+6.2f} {unit}")
    unit = control_unit(act, slide) if on_joint else "ctrl"
    return lambda u: f"{u:+6.2f} {unit}"


_DYN_OK = (int(mujoco.mjtDyn.mjDYN_NONE), int(mujoco.mjtDyn.mjDYN_FILTER), int(mujoco.mjtDyn.mjDYN_FILTEREXACT))
_GAIN_OK = (int(mujoco.mjtGain.mjGAIN_FIXED), int(mujoco.mjtGain.mjGAIN_AFFINE))
_BIAS_OK = (int(mujoco.mjtBias.mjBIAS_NONE), int(mujoco.mjtBias.mjBIAS_AFFINE))


def check_representable(mj: mujoco.MjModel, path: str) -> None:
    """UserError (one line) naming the first actuator whose law the diagnosis cannot represent,
    and why: an activation state (a ``dyntype`` filter, integrator or muscle) the recordings do
    not carry and cannot be rebuilt from the commands (an integrator's, which depends on where it
    started; a muscle's), a muscle's or a user-defined gain or bias. A first-order filter
    (``dyntype`` filter or filterexact) is rebuilt from the recorded commands."""
    for a in range(mj.nu):
        name = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"#{a}"
        dyn, gain, bias = int(mj.actuator_dyntype[a]), int(mj.actuator_gaintype[a]), int(mj.actuator_biastype[a])
        if dyn not in _DYN_OK:
            raise UserError(f"--approx {path}: actuator '{name}' has dyntype {mujoco.mjtDyn(dyn).name[6:].lower()}, "
                            f"an activation state that the recordings do not carry and the diagnosis cannot "
                            f"rebuild from the commands; give it dyntype=\"none\" or \"filter\" (motor, position, "
                            f"velocity, general)")
        if gain not in _GAIN_OK or bias not in _BIAS_OK:
            what = mujoco.mjtGain(gain).name if gain not in _GAIN_OK else mujoco.mjtBias(bias).name
            raise UserError(f"--approx {path}: actuator '{name}' has a {what[7:].lower()} law (gaintype/biastype), "
                            f"which the diagnosis cannot represent; it takes fixed or affine gains and biases "
                            f"(motor, position, velocity, general)")
