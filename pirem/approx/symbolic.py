r"""Closed-form equations of motion of a small kinematic tree, by SymPy, for the derived models'
differentiable copy (:mod:`pirem.approx.rigid`).

The copy's numeric form evaluates every body's rotation, Jacobians and their rates as dense 3×3
and 3×nv arrays at every call; most of their entries are structural zeros (a hinge about a
coordinate axis, a body frame aligned with its parent's), which XLA keeps. Here the same
quantities are derived once, symbolically, from the MjModel's arrays:

.. math:: M(q) = \mathrm{diag}(\text{armature}) + \sum_b m_b J_{v,b}^\top J_{v,b} + J_{\omega,b}^\top I_b J_{\omega,b},

.. math:: c(q, \dot q) = \sum_b m_b J_{v,b}^\top (g - \dot J_{v,b}\dot q)
          - J_{\omega,b}^\top (I_b \dot J_{\omega,b}\dot q + \omega_b \times I_b \omega_b),

with :math:`J_{v,b} = \partial c_b / \partial q` (the centre of mass c_b), I_b the body's inertia
about it in world axes and :math:`\dot J\dot q = \sum_k \partial (J\dot q)/\partial q_k\,\dot q_k`
(Kane's form, as the numeric copy). SymPy drops the zeros, common subexpressions are shared, and
the result is emitted as JAX code: a cart-pole's copy becomes the paper's analytic equations.
Expressions swell with the tree's depth, so trees of more than :data:`MAX_DOF` dofs keep the
numeric form.
"""
from __future__ import annotations

import mujoco
import numpy as np
import sympy as sp

_HINGE = int(mujoco.mjtJoint.mjJNT_HINGE)

MAX_DOF = 4   # a 4-dof chain derives in about a second; a 6-dof arm's terms take ~7 s and 240k operations


def _const(x) -> sp.Expr:
    """A float as SymPy sees it: exact 0 and ±1 (so they vanish or fold), else its full precision."""
    x = float(x)
    if abs(x) < 1e-15:
        return sp.Integer(0)
    if x in (1.0, -1.0):
        return sp.Integer(int(x))
    return sp.Float(x, 17)


def _mat(a) -> sp.Matrix:
    a = np.asarray(a, float)
    return sp.Matrix(a.shape[0], a.shape[1] if a.ndim == 2 else 1, [_const(v) for v in a.ravel()])


def _rotation(axis: sp.Matrix, angle) -> sp.Matrix:
    """Rodrigues: I + sin(angle) K + (1 - cos(angle)) K^2 for the unit ``axis``."""
    K = sp.Matrix([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return sp.eye(3) + sp.sin(angle) * K + (1 - sp.cos(angle)) * (K * K)


def _bodies(A, q):
    """Per body: world rotation and centre of mass; per dof: world axis (as the numeric copy's
    ``_kinematics``, symbolically in q)."""
    frames, rots, coms, axes = [(sp.eye(3), sp.zeros(3, 1))], [], [], {}
    for parent, pos, rot, joints, ipos, _ in A.tree:
        R_p, p_p = frames[parent]
        R, p = R_p * _mat(rot), p_p + R_p * _mat(pos)
        for dof, kind, axis, anchor, ref in joints:
            ax, an = _mat(axis), _mat(anchor)
            axes[dof] = R * ax
            if kind == _HINGE:
                J = _rotation(ax, q[dof] - _const(ref))
                p = p + R * (an - J * an)
                R = R * J
            else:
                p = p + R * (ax * (q[dof] - _const(ref)))
        frames.append((R, p))
        rots.append(R)
        coms.append(p + R * _mat(ipos))
    return rots, coms, axes


def _shorter(expr: sp.Expr, pythagoras: dict, max_ops: int = 400) -> sp.Expr:
    """``expr`` with sin^2 = 1 - cos^2 substituted and expanded, where that is shorter (a pole's
    m l^2/4 (sin^2 + cos^2) is a constant); left alone past ``max_ops`` operations (expansion
    swells a deep chain's terms)."""
    n = sp.count_ops(expr)
    if n > max_ops:
        return expr
    short = sp.expand(expr.subs(pythagoras))
    return short if sp.count_ops(short) < n else expr


def mass_and_bias(A):
    """A function (qpos (nv,), qvel (nv,)) -> (M as rows of scalars, c as nv scalars), JAX-traceable,
    from the copy's arrays ``A`` (:func:`pirem.approx.rigid._read`); None past :data:`MAX_DOF`."""
    nv = A.nv
    if nv > MAX_DOF:
        return None
    q, v = sp.symbols(f"q0:{nv}"), sp.symbols(f"v0:{nv}")
    qv, vv = sp.Matrix(q), sp.Matrix(v)
    rots, coms, axes = _bodies(A, q)
    M, c, g = sp.diag(*[_const(a) for a in A.armature]), sp.zeros(nv, 1), _mat(A.gravity)
    for b, (R, com) in enumerate(zip(rots, coms)):
        m, inertia = float(A.mass[b + 1]), A.tree[b][5]
        if not A.chain[b] or (m == 0 and not np.any(inertia)):
            continue
        Jv, Jw = com.jacobian(qv), sp.zeros(3, nv)
        for d in A.chain[b]:
            if A.kinds[d] == _HINGE:
                Jw[:, d] = axes[d]
        w = Jw * vv
        av = sum(((Jv * vv).diff(q[k]) * v[k] for k in A.chain[b]), sp.zeros(3, 1))
        aw = sum((w.diff(q[k]) * v[k] for k in A.chain[b]), sp.zeros(3, 1))
        I = R * _mat(inertia) * R.T
        M = M + _const(m) * Jv.T * Jv + Jw.T * I * Jw
        c = c + _const(m) * Jv.T * (g - av) - Jw.T * (I * aw + w.cross(I * w))
    lower = [(i, j) for i in range(nv) for j in range(i + 1)]
    pythagoras = {sp.sin(qi) ** 2: 1 - sp.cos(qi) ** 2 for qi in q}
    f = sp.lambdify([q, v], [_shorter(M[i, j], pythagoras) for i, j in lower] + [_shorter(e, pythagoras) for e in c],
                    modules="jax", cse=True)

    def terms(qpos, qvel):
        out = f(tuple(qpos[i] for i in range(nv)), tuple(qvel[i] for i in range(nv)))
        rows = [[None] * nv for _ in range(nv)]
        for (i, j), e in zip(lower, out):
            rows[i][j] = rows[j][i] = e
        return rows, out[len(lower):]

    return terms
