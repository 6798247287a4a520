r"""Route (b) of the plant contract: the approximate model derived from the MJCF itself.

With ``<text name="pirem.approx" data="mjcf"/>`` the approximate model is *the same
MJCF file* with the elements that ``pirem.unmodeled`` marks made inert, simulated by
MuJoCo. No Python names the plant: its state is read from its joints, and

1. pi^a is found on the derived model by the seed's own route, PILCO on the simulated
   model (Algorithm 1, line 1: "simulation time"): the ``pilco`` method of
   :mod:`pirem.train`, run on the derived MuJoCo model as if it were the real system,
   into ``RUN_DIR/pia_search``;
2. the nominal trajectory (x^a_t, u^a_t) of line 2 is pi^a simulated on the derived
   model from the start state, without noise;
3. PI-REM then runs as usual: it only ever needs x^a_t and u^a_t.

What ``pirem.unmodeled`` may name (space-separated; see docs/plants.md):

=========================  ============================================================
``TENDON``                 a tendon: its stiffness, damping and friction set to 0
                           (a tether, a rubber band, a dead-band spring)
``GEOM``                   a geom: its contacts switched off (contype = conaffinity = 0;
                           a wall, a bumper, an obstacle)
``EQUALITY``               an equality constraint: deactivated
``JOINT.ATTR``             a joint's passive ``damping``, ``frictionloss`` (Coulomb
                           friction), ``stiffness`` or ``armature``, set to 0
=========================  ============================================================

The state is x = [q_1, q_1_dot, q_2, q_2_dot, ...] over the model's hinge and slide
joints in file order; its columns are named ``JOINT`` and ``JOINT_dot``.
"""
from __future__ import annotations

from typing import NamedTuple

import mujoco

from pirem.approx import ApproxModel
from pirem.errors import UserError

NAME = "mjcf"
_HINGE, _SLIDE = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)


class Mark(NamedTuple):
    """One element the approximate model leaves out: kind (tendon, geom, equality,
    joint), its name, and for a joint the attribute zeroed."""

    kind: str
    name: str
    attr: str = ""

    def __str__(self):
        return f"{self.name}.{self.attr}" if self.attr else self.name


def _id(mj, obj, name):
    return mujoco.mj_name2id(mj, obj, name)


# JOINT.ATTR -> the MjModel array holding it and whether it is indexed by dof or by joint
JOINT_FIELDS = {"damping": ("dof_damping", "dof"), "frictionloss": ("dof_frictionloss", "dof"),
                "stiffness": ("jnt_stiffness", "jnt"), "armature": ("dof_armature", "dof")}


def _joint_field(mj, jid, attr):
    """(array, index) of joint ``jid``'s ``attr`` in ``mj``."""
    field, by = JOINT_FIELDS[attr]
    return getattr(mj, field), (mj.jnt_dofadr[jid] if by == "dof" else jid)


def parse_marks(mj: mujoco.MjModel, text: str, path: str) -> list[Mark]:
    """The items of ``pirem.unmodeled``, resolved against the model; a name that is not
    a markable element, or marks nothing that acts, is a UserError (one line)."""
    marks = []
    for item in text.split():
        name, _, attr = item.partition(".")
        if attr:
            jid = _id(mj, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise UserError(f"{path}: pirem.unmodeled item '{item}' names joint '{name}', which the "
                                f"model does not have")
            if attr not in JOINT_FIELDS:
                raise UserError(f"{path}: pirem.unmodeled item '{item}': a joint's {attr} cannot be left "
                                f"out; use one of {', '.join(JOINT_FIELDS)}")
            values, i = _joint_field(mj, jid, attr)
            if values[i] == 0:
                raise UserError(f"{path}: pirem.unmodeled item '{item}': joint '{name}' has no {attr} "
                                f"(it is 0), so there is nothing to leave out; remove the item")
            marks.append(Mark("joint", name, attr))
            continue
        found = [kind for kind, obj in (("tendon", mujoco.mjtObj.mjOBJ_TENDON),
                                        ("geom", mujoco.mjtObj.mjOBJ_GEOM),
                                        ("equality", mujoco.mjtObj.mjOBJ_EQUALITY))
                 if _id(mj, obj, name) >= 0]
        if _id(mj, mujoco.mjtObj.mjOBJ_ACTUATOR, name) >= 0:
            raise UserError(f"{path}: pirem.unmodeled names actuator '{name}': the approximate model "
                            f"cannot leave out the control; mark what acts on the plant instead")
        if not found and _id(mj, mujoco.mjtObj.mjOBJ_JOINT, name) >= 0:
            raise UserError(f"{path}: pirem.unmodeled names joint '{name}': a joint is part of the state "
                            f"and cannot be left out; mark one of its forces, e.g. {name}.frictionloss")
        if not found:
            raise UserError(f"{path}: pirem.unmodeled names '{name}', which is not a tendon, geom or "
                            f"equality of the model (joint forces are written JOINT.ATTR, e.g. hinge.damping)")
        if len(found) > 1:
            raise UserError(f"{path}: pirem.unmodeled name '{name}' is both a {found[0]} and a {found[1]}; "
                            f"rename one of them")
        kind = found[0]
        if kind == "geom":
            gid = _id(mj, mujoco.mjtObj.mjOBJ_GEOM, name)
            if mj.geom_contype[gid] == 0 and mj.geom_conaffinity[gid] == 0:
                raise UserError(f"{path}: pirem.unmodeled names geom '{name}', which has no contacts "
                                f"(contype = conaffinity = 0), so leaving it out changes nothing; remove it")
        if kind == "tendon":
            tid = _id(mj, mujoco.mjtObj.mjOBJ_TENDON, name)
            if mj.tendon_stiffness[tid] == 0 and mj.tendon_damping[tid] == 0 and mj.tendon_frictionloss[tid] == 0:
                raise UserError(f"{path}: pirem.unmodeled names tendon '{name}', which has no stiffness, "
                                f"damping or friction, so leaving it out changes nothing; remove it")
        marks.append(Mark(kind, name))
    return marks


def without(mj: mujoco.MjModel, marks: list[Mark]) -> mujoco.MjModel:
    """A copy of ``mj`` with every marked element made inert: what the approximate model assumes."""
    out = mj.__copy__()
    for m in marks:
        if m.kind == "tendon":
            tid = _id(out, mujoco.mjtObj.mjOBJ_TENDON, m.name)
            out.tendon_stiffness[tid] = 0.0
            out.tendon_damping[tid] = 0.0
            out.tendon_frictionloss[tid] = 0.0
        elif m.kind == "geom":
            gid = _id(out, mujoco.mjtObj.mjOBJ_GEOM, m.name)
            out.geom_contype[gid] = 0
            out.geom_conaffinity[gid] = 0
        elif m.kind == "equality":
            out.eq_active0[_id(out, mujoco.mjtObj.mjOBJ_EQUALITY, m.name)] = 0
        else:
            values, i = _joint_field(out, _id(out, mujoco.mjtObj.mjOBJ_JOINT, m.name), m.attr)
            values[i] = 0.0
    return out


def _no_dynamics(*_):
    raise TypeError("a derived ('mjcf') approximate model is simulated by MuJoCo; it has no JAX "
                    "dynamics (use pirem.derived.nominal)")


def state_model(mj: mujoco.MjModel, path: str) -> ApproxModel:
    """The derived model's state description: every hinge and slide joint, in file order,
    position then velocity (x = [q_1, q_1_dot, ...]); no analytic dynamics."""
    coords, names, slides = [], [], []
    for jid in range(mj.njnt):
        jname = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_JOINT, jid)
        if int(mj.jnt_type[jid]) not in (_HINGE, _SLIDE):
            raise UserError(f"{path}: joint '{jname or jid}' is a free or ball joint; a derived ('mjcf') "
                            f"approximate model handles hinge and slide joints only")
        if not jname:
            raise UserError(f"{path}: joint {jid} has no name; name every joint (it names the state "
                            f"columns), e.g. <joint name=\"shoulder\" .../>")
        coords += [(jname, "pos"), (jname, "vel")]
        names += [jname, f"{jname}_dot"]
        if int(mj.jnt_type[jid]) == _SLIDE:
            slides.append(jname)
    if not coords:
        raise UserError(f"{path}: the model has no joints, so there is no state to control")
    actuated = ""
    if mj.nu and int(mj.actuator_trntype[0]) == int(mujoco.mjtTrn.mjTRN_JOINT):
        actuated = mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_JOINT, int(mj.actuator_trnid[0, 0])) or ""
    return ApproxModel(NAME, tuple(names), tuple(coords), read_params=lambda _mj: {},
                       dynamics=_no_dynamics, actuated=actuated, slide_joints=tuple(slides))


def derive(mj: mujoco.MjModel, text: str, path: str) -> tuple[mujoco.MjModel, list[Mark]]:
    """The derived approximate model for a plant whose ``pirem.approx`` is 'mjcf'.
    Refused, with the reason, when nothing is marked."""
    marks = parse_marks(mj, text, path)
    if not marks:
        raise UserError(f"{path}: pirem.approx is '{NAME}' but pirem.unmodeled marks nothing, so the "
                        f"approximate model would be the plant itself; name the elements it leaves out, "
                        f"e.g. <text name=\"pirem.unmodeled\" data=\"wall hinge.frictionloss\"/>")
    return without(mj, marks), marks
