r"""A differentiable copy of a derived (``mjcf``) approximate model, in JAX.

The derived model is the plant's own MJCF with its unmodeled parts inert; MuJoCo simulates it,
but the re-planning search of the analytic route needs gradients through the model. For the
plants people bring as control tasks — a kinematic tree of hinge and slide joints, motors or
affine servos on those joints, passive springs, damping, armature, fixed tendons — the equations
of motion follow from the MjModel's arrays by Lagrange's equations,

.. math:: M(q)\,\ddot q = \tau(q, \dot q, u) - \Big(\frac{\partial^2 T}{\partial \dot q\,\partial q}\dot q
          - \frac{\partial T}{\partial q} + \frac{\partial V}{\partial q}\Big),
          \qquad M = \frac{\partial^2 T}{\partial \dot q^2},

with the kinetic energy T of every body (its centre of mass's velocity and its angular velocity,
from forward kinematics by JAX's forward-mode derivative) and the gravity potential V, all
differentiated by JAX. :func:`copy` builds it, or says why the file has what it cannot hold
(contacts, equality constraints, spatial tendons, fluid forces, activation dynamics); the result
is checked against MuJoCo's ``mj_forward`` at load (``tests/test_rigid.py``: to 1e-9).

Left out on purpose, and said in ``docs/plants.md``: joint limits (a constraint; the plans may
cross a limit that the real rollouts then meet). A dof's friction loss F, which MuJoCo solves as
a soft constraint, is here that constraint for the dof alone (:func:`_friction_forces`): the
force that would bring the dof's velocity to rest within MuJoCo's time constant for it
(``dof_solref[0]``, 0.02 s by default), clipped to [-F, F]. It holds a stuck joint against
smaller forces and opposes a sliding one with F, as MuJoCo's does; a smoothed Coulomb force
(tanh over ``COULOMB_EPS``) does neither at low speed, which decides a balance (measured:
``docs/results.md``, "Third-party files").
"""
from __future__ import annotations

import hashlib
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from pirem.approx import ApproxModel

_HINGE, _SLIDE = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)


def unsupported(mj: mujoco.MjModel) -> str | None:
    """Why the MjModel's dynamics are beyond this copy, or None."""
    if mj.neq:
        return "equality constraints"
    if any(int(t) not in (_HINGE, _SLIDE) for t in mj.jnt_type):
        return "a free or ball joint"
    for t in _acting_tendons(mj):
        for w in range(mj.tendon_adr[t], mj.tendon_adr[t] + mj.tendon_num[t]):
            if int(mj.wrap_type[w]) != int(mujoco.mjtWrap.mjWRAP_JOINT):
                return "a spatial tendon that exerts a force"
        if mj.tendon_frictionloss[t] or mj.tendon_limited[t]:
            return "a tendon with friction loss or a length limit"
    if np.any(mj.opt.wind) or mj.opt.density or mj.opt.viscosity:
        return "fluid forces (wind, density, viscosity)"
    if np.any(mj.body_gravcomp):
        return "gravity compensation"
    if mj.na or np.any(mj.actuator_dyntype != int(mujoco.mjtDyn.mjDYN_NONE)):
        return "actuator dynamics (a filter, integrator or muscle)"
    for a in range(mj.nu):
        if int(mj.actuator_trntype[a]) != int(mujoco.mjtTrn.mjTRN_JOINT):
            return "an actuator that does not drive a joint directly"
        affine = (int(mujoco.mjtBias.mjBIAS_NONE), int(mujoco.mjtBias.mjBIAS_AFFINE))
        fixed = int(mj.actuator_gaintype[a]) == int(mujoco.mjtGain.mjGAIN_FIXED)
        if not fixed or int(mj.actuator_biastype[a]) not in affine:
            return "an actuator whose gain or bias is not affine"
    if _contacts_possible(mj):
        return "contacts"
    return None


def _acting_tendons(mj) -> list[int]:
    """The tendons that exert a force (an inert one, a derived model's unmodeled spring, does not)."""
    return [t for t in range(mj.ntendon) if mj.tendon_stiffness[t] or mj.tendon_damping[t]
            or mj.tendon_frictionloss[t] or mj.tendon_limited[t]]


def _contacts_possible(mj) -> bool:
    """Whether two geoms on different bodies (not parent and child) can collide."""
    if mj.opt.disableflags & (int(mujoco.mjtDisableBit.mjDSBL_CONTACT) | int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)):
        return False
    for a in range(mj.ngeom):
        for b in range(a + 1, mj.ngeom):
            ba, bb = int(mj.geom_bodyid[a]), int(mj.geom_bodyid[b])
            if ba == bb or int(mj.body_parentid[ba]) == bb or int(mj.body_parentid[bb]) == ba:
                continue
            if ba == 0 and bb == 0:
                continue
            if (mj.geom_contype[a] & mj.geom_conaffinity[b]) or (mj.geom_contype[b] & mj.geom_conaffinity[a]):
                if int(mj.body_weldid[ba]) != int(mj.body_weldid[bb]):
                    return True
    return False


def _quat_mat(q) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.asarray(q, float))
    return m.reshape(3, 3)


def _axis_rotation(axis, angle):
    """Rodrigues: the rotation by ``angle`` about the unit ``axis`` (a constant: K, K^2 folded)."""
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + jnp.sin(angle) * K + (1.0 - jnp.cos(angle)) * (K @ K)


def _tree(mj):
    """Per body (1 ..): parent, local position and rotation, its joints (dof index, type, axis,
    anchor, reference), centre of mass, inertia about it (world-aligned in the body's frame)."""
    out = []
    for b in range(1, mj.nbody):
        joints = [(int(mj.jnt_dofadr[j]), int(mj.jnt_type[j]), np.asarray(mj.jnt_axis[j], float),
                   np.asarray(mj.jnt_pos[j], float), float(mj.qpos0[mj.jnt_qposadr[j]]))
                  for j in range(mj.jnt_bodyid.size) if int(mj.jnt_bodyid[j]) == b]
        R_i = _quat_mat(mj.body_iquat[b])
        out.append((int(mj.body_parentid[b]), np.asarray(mj.body_pos[b], float), _quat_mat(mj.body_quat[b]),
                    joints, np.asarray(mj.body_ipos[b], float), R_i @ np.diag(mj.body_inertia[b]) @ R_i.T))
    return out


def _cross(a, b):
    return jnp.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _zero(v) -> bool:
    """A structural zero: a Python number 0 (a traced value never is)."""
    return isinstance(v, (int, float)) and v == 0


def _total(terms, start=0.0):
    """start + the sum of the terms that are not structural zeros (no operation for a zero)."""
    out = start
    for t in terms:
        if not _zero(t):
            out = t if _zero(out) else out + t
    return out


def _ldl(M):
    """The LDL^T factors (L, D) of a small symmetric positive definite M (rows of scalars),
    unrolled into scalar operations, structural zeros skipped (XLA fuses them; a LAPACK call
    per step costs more on a CPU, and LDL^T needs no square root)."""
    n = len(M)
    L, D = [[0.0] * n for _ in range(n)], [None] * n
    for j in range(n):
        D[j] = _total((-L[j][k] * L[j][k] * D[k] for k in range(j) if not _zero(L[j][k])), M[j][j])
        for i in range(j + 1, n):
            num = _total((-L[i][k] * L[j][k] * D[k] for k in range(j)
                          if not (_zero(L[i][k]) or _zero(L[j][k]))), M[i][j])
            L[i][j] = 0.0 if _zero(num) else num / D[j]
    return L, D


def _ldl_solve(L, D, b):
    """M^-1 b from M's factors :func:`_ldl` (b: a row of scalars)."""
    n = len(D)
    y = []
    for i in range(n):
        y.append(_total((-L[i][k] * y[k] for k in range(i) if not _zero(L[i][k])), b[i]))
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = _total((-L[k][i] * x[k] for k in range(i + 1, n) if not _zero(L[k][i])), y[i] / D[i])
    return jnp.stack([jnp.asarray(v, dtype=jnp.result_type(float)) for v in x])


def _chains(tree, nbody: int) -> list[set]:
    """Per body (1 ..): the dofs of its own joints and of all its ancestors'."""
    own = [set()] + [{dof for dof, *_ in joints} for _, _, _, joints, _, _ in tree]
    parent = [0] + [p for p, *_ in tree]
    out = []
    for b in range(1, nbody):
        dofs, k = set(), b
        while k:
            dofs |= own[k]
            k = parent[k]
        out.append(dofs)
    return out


def _read(mj: mujoco.MjModel, base: ApproxModel) -> SimpleNamespace:
    """Every MjModel array the copy reads, with MuJoCo's disable flags applied."""
    reason = unsupported(mj)
    if reason:
        raise ValueError(reason)
    tree, nv = _tree(mj), mj.nv
    kinds = [int(mj.jnt_type[mj.dof_jntid[d]]) for d in range(nv)]
    off = lambda bit: bool(mj.opt.disableflags & int(bit))  # noqa: E731
    D = mujoco.mjtDisableBit
    spring_on = 0.0 if off(D.mjDSBL_SPRING) else 1.0
    damper_on = 0.0 if off(D.mjDSBL_DAMPER) else 1.0
    friction_on = 0.0 if off(D.mjDSBL_CONSTRAINT) or off(D.mjDSBL_FRICTIONLOSS) else 1.0
    qadr = np.array([mj.jnt_dofadr[mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in base.joints])
    gravity = np.zeros(3) if off(D.mjDSBL_GRAVITY) else np.asarray(mj.opt.gravity, float)
    armature, damping = np.asarray(mj.dof_armature, float), damper_on * np.asarray(mj.dof_damping, float)
    friction = friction_on * np.asarray(mj.dof_frictionloss, float)
    friction_tau = np.maximum(np.asarray(mj.dof_solref[:, 0], float), float(mj.opt.timestep))
    stiffness = spring_on * np.array([mj.jnt_stiffness[mj.dof_jntid[d]] for d in range(nv)])
    spring_ref = np.array([mj.qpos_spring[mj.jnt_qposadr[mj.dof_jntid[d]]] for d in range(nv)])
    wraps = lambda t: range(mj.tendon_adr[t], mj.tendon_adr[t] + mj.tendon_num[t])  # noqa: E731
    tendons = [(np.array([mj.jnt_dofadr[mj.wrap_objid[w]] for w in wraps(t)]),
                np.array([mj.wrap_prm[w] for w in wraps(t)]),
                spring_on * float(mj.tendon_stiffness[t]), damper_on * float(mj.tendon_damping[t]),
                np.asarray(mj.tendon_lengthspring[t])) for t in _acting_tendons(mj)]
    clamp = not off(D.mjDSBL_CLAMPCTRL)
    acts = [(int(mj.jnt_dofadr[mj.actuator_trnid[a, 0]]), float(mj.actuator_gear[a, 0]),
             float(mj.actuator_gainprm[a, 0]), np.asarray(mj.actuator_biasprm[a, :3], float),
             clamp and bool(mj.actuator_ctrllimited[a]), np.asarray(mj.actuator_ctrlrange[a], float),
             bool(mj.actuator_forcelimited[a]), np.asarray(mj.actuator_forcerange[a], float)) for a in range(mj.nu)]
    return SimpleNamespace(
        tree=tree, nv=nv, kinds=kinds, qadr=qadr, gravity=gravity, armature=armature, damping=damping,
        friction=friction, friction_tau=friction_tau, stiffness=stiffness, spring_ref=spring_ref, tendons=tendons,
        acts=[] if off(D.mjDSBL_ACTUATION) else acts, mass=np.asarray(mj.body_mass, float),
        dof_of=[int(np.flatnonzero(qadr == d)[0]) for d in range(nv)],   # the state joint of each dof
        chain=_chains(tree, mj.nbody))   # per body: the dofs that move it (its joints and its ancestors')


def _kinematics(A, qpos):
    """Per body: world rotation and centre of mass; per dof: world axis and anchor."""
    frames, rots, coms, axes, anchors = [(jnp.eye(3), jnp.zeros(3))], [], [], {}, {}
    for parent, pos, rot, joints, ipos, _ in A.tree:
        R_p, p_p = frames[parent]
        R, p = R_p @ rot, p_p + R_p @ pos
        for dof, kind, axis, anchor, ref in joints:
            axes[dof], anchors[dof] = R @ axis, p + R @ anchor
            if kind == _HINGE:
                J = _axis_rotation(axis, qpos[dof] - ref)
                p = p + R @ (anchor - J @ anchor)
                R = R @ J
            else:
                p = p + R @ (axis * (qpos[dof] - ref))
                anchors[dof] = p + R @ anchor
        frames.append((R, p))
        rots.append(R)
        coms.append(p + R @ ipos)
    return rots, coms, axes, anchors


def _jacobians(A, qpos):
    """Per body: (3, nv) linear Jacobian of its centre of mass and (3, nv) angular one."""
    rots, coms, axes, anchors = _kinematics(A, qpos)
    out = []
    for b, (R, c) in enumerate(zip(rots, coms)):
        zero = jnp.zeros(3)
        jv = [(_cross(axes[d], c - anchors[d]) if A.kinds[d] == _HINGE else axes[d]) if d in A.chain[b] else zero
              for d in range(A.nv)]
        jw = [(axes[d] if A.kinds[d] == _HINGE else zero) if d in A.chain[b] else zero for d in range(A.nv)]
        out.append((R, jnp.stack(jv, axis=1), jnp.stack(jw, axis=1)))
    return out


def _generalized_force(A, qpos, qvel, u):
    """The joints' passive, tendon and actuator forces: a list of nv scalars (no scatter)."""
    tau = [_total((-A.damping[d] * qvel[d] if A.damping[d] else 0.0,
                   -A.stiffness[d] * (qpos[d] - A.spring_ref[d]) if A.stiffness[d] else 0.0)) for d in range(A.nv)]
    for dofs, coef, k, d, (lo, hi) in A.tendons:
        L = sum(c * qpos[i] for c, i in zip(coef, dofs))
        Ld = sum(c * qvel[i] for c, i in zip(coef, dofs))
        stretch = L - jnp.clip(L, lo, hi) if hi > lo else L - lo
        for c, i in zip(coef, dofs):
            tau[i] = tau[i] + c * (-k * stretch - d * Ld)
    u = jnp.atleast_1d(u)
    for a, (dof, gear, gain, bias, climited, crange, flimited, frange) in enumerate(A.acts):
        c = u[a] if a < u.shape[0] else 0.0
        c = jnp.clip(c, *crange) if climited else c
        force = _total((gain * c if gain else 0.0, bias[1] * gear * qpos[dof] if bias[1] else 0.0,
                        bias[2] * gear * qvel[dof] if bias[2] else 0.0), float(bias[0]))
        if flimited:
            force = jnp.clip(force, *frange)
        tau[dof] = tau[dof] + gear * force
    return tau


def _numeric_terms(A, qpos, qvel):
    """M (nv, nv) and the bias forces (nv,) of :func:`_forced`, evaluated numerically."""
    now, rate = jax.jvp(lambda qp: _jacobians(A, qp), (qpos,), (qvel,))
    M, bias = jnp.diag(jnp.asarray(A.armature, dtype=qpos.dtype)), jnp.zeros(A.nv, dtype=qpos.dtype)
    for b, ((R, Jv, Jw), (_, dJv, dJw)) in enumerate(zip(now, rate)):
        m, I = A.mass[b + 1], R @ A.tree[b][5] @ R.T
        w = Jw @ qvel
        M = M + m * Jv.T @ Jv + Jw.T @ I @ Jw
        bias = bias + m * Jv.T @ (A.gravity - dJv @ qvel) - Jw.T @ (I @ (dJw @ qvel) + _cross(w, I @ w))
    return M, bias


def _forced(A, x, u, Q, terms=None):
    """Kane's form of the Newton-Euler equations, projected on the joints by each body's
    Jacobians J_v (centre of mass) and J_w: M q_dd = tau + sum_b J_v^T m g
    - sum_b [J_v^T m J_v_dot q_d + J_w^T (I J_w_dot q_d + w x I w)], M = sum_b m J_v^T J_v +
    J_w^T I J_w + armature; J_dot q_d by one forward-mode derivative along q_d. ``terms``: M and
    the bias in closed form (:func:`pirem.approx.symbolic.mass_and_bias`), the same equations."""
    qpos = jnp.stack([x[2 * i] for i in A.dof_of])
    qvel = jnp.stack([x[2 * i + 1] for i in A.dof_of])
    tau = _generalized_force(A, qpos, qvel, u)
    M, bias = terms(qpos, qvel) if terms is not None else _numeric_terms(A, qpos, qvel)
    factors = _ldl(M)
    qacc = _ldl_solve(*factors, [tau[d] + Q[A.dof_of[d]] + bias[d] for d in range(A.nv)])
    if np.any(A.friction):
        qacc = qacc + _friction_forces(A, factors, qvel, qacc)
    return jnp.stack([v for i in range(len(A.qadr)) for v in (x[2 * i + 1], qacc[A.qadr[i]])])


def _friction_forces(A, factors, qvel, qacc_free):
    """The acceleration that the dofs' friction loss adds to ``qacc_free`` (every other force's):
    per dof d with a friction loss F_d, the force f_d = clip(-(a_d + v_d / tau_d) / (M^-1)_dd,
    -F_d, F_d), which would bring v_d to rest within tau_d (MuJoCo's time constant for the
    dof's friction constraint) with the other dofs free; each dof's force on its own (one
    Jacobi step where several have friction); ``factors``: M's (:func:`_ldl`). Returns M^-1 f (nv,)."""
    out = jnp.zeros(A.nv, dtype=qacc_free.dtype)
    for d in range(A.nv):
        if not A.friction[d]:
            continue
        col = _ldl_solve(*factors, [1.0 if i == d else 0.0 for i in range(A.nv)])   # M^-1 e_d
        hold = -(qacc_free[d] + qvel[d] / A.friction_tau[d]) / col[d]
        out = out + jnp.clip(hold, -A.friction[d], A.friction[d]) * col
    return out


def copy(mj: mujoco.MjModel, base: ApproxModel, symbolic_form: bool = True) -> ApproxModel:
    """The derived model ``mj`` as an analytic model with ``base``'s state (every joint's position
    then velocity, :func:`pirem.derived.state_model`); its arrays are baked in (no params), and its
    name carries their :func:`digest`. ``symbolic_form``: M and the bias in closed form
    (:mod:`pirem.approx.symbolic`, trees up to its ``MAX_DOF`` dofs), else evaluated numerically."""
    A = _read(mj, base)
    from pirem.approx import symbolic  # SymPy (0.7 s to import) only where a copy is built
    terms = symbolic.mass_and_bias(A) if symbolic_form else None

    def forced(p, x, u, Q):
        return _forced(A, x, u, Q, terms)

    def dynamics(p, x, u):
        return forced(p, x, u, jnp.zeros(len(base.joints), dtype=x.dtype))

    name = f"{base.name}-jax{'' if terms else '-numeric'}-{digest(mj)}"
    return ApproxModel(name, base.state_names, base.coords, lambda _mj: {}, dynamics,
                       forced, base.actuated, {}, base.slide_joints)


def digest(mj: mujoco.MjModel) -> str:
    """A short hash of every MjModel array the copy reads: it names the model, and compiled code
    is cached by name (a model corrected by a discovery is another)."""
    h = hashlib.sha1()
    for name in _READ:
        h.update(np.ascontiguousarray(getattr(mj, name)).tobytes())
    h.update(np.ascontiguousarray(mj.opt.gravity).tobytes() + int(mj.opt.disableflags).to_bytes(8, "little"))
    return h.hexdigest()[:12]


_READ = ("body_parentid", "body_pos", "body_quat", "body_ipos", "body_iquat", "body_inertia", "body_mass",
         "jnt_bodyid", "jnt_type", "jnt_axis", "jnt_pos", "qpos0", "qpos_spring", "jnt_stiffness", "dof_armature",
         "dof_damping", "dof_frictionloss", "tendon_stiffness", "tendon_damping", "tendon_lengthspring", "wrap_prm",
         "actuator_gear", "actuator_gainprm", "actuator_biasprm", "actuator_ctrlrange", "actuator_forcerange",
         "actuator_ctrllimited", "actuator_forcelimited", "jnt_dofadr", "jnt_qposadr", "dof_jntid", "tendon_adr",
         "tendon_num", "wrap_objid", "actuator_trnid")


def substeps(model: ApproxModel, x0, ctrl_dt: float, max_substep_s: float) -> int:
    """RK4 substeps per control period: at most ``max_substep_s`` each, and short enough for the
    model's fastest mode at ``x0`` (|eigenvalue| x substep <= 1, inside RK4's stability region
    of 2.8): a stiff servo needs more than a pendulum."""
    A = jax.jacfwd(lambda x: model.dynamics({}, x, 0.0))(jnp.asarray(x0, jnp.float64))
    fastest = float(np.max(np.abs(np.linalg.eigvals(np.asarray(A)))))
    return max(1, int(np.ceil(ctrl_dt / max_substep_s - 1e-9)), int(np.ceil(ctrl_dt * fastest)))
