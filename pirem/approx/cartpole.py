r"""The paper's approximate cart-pole (Sec. 3, "Cart-pole swing-up"):

.. math::
    (m_c + m_p)\ddot p + \tfrac12 m_p l \ddot\theta\cos\theta
        - \tfrac12 m_p l \dot\theta^2 \sin\theta = u - b\dot p,

    2 l \ddot\theta + 3 \ddot p \cos\theta + 3 g \sin\theta = 0,

θ = 0 hanging down, p the cart position in m (positive along the rail's +x),
u the horizontal force on the cart in N, b the cart's viscous friction in
N s/m. The second equation is the pole's for a uniform rod; written with the
pole's inertia I about its centre of mass it is
:math:`(I + \tfrac14 m_p l^2)\ddot\theta + \tfrac12 m_p l\,\ddot p\cos\theta
+ \tfrac12 m_p g l \sin\theta = 0`, which is the seed's equation when
:math:`I = m_p l^2 / 12`. We use that form, so a non-uniform pole in a
user's MJCF is still modelled right; for the shipped plants both agree.

State x = [p, p_dot, theta, theta_dot] (the paper's order). m_c, m_p, l, I,
b and g are read from the MJCF: the body moved by joint ``slider`` (the
cart), the body moved by joint ``hinge`` (the pole: mass, centre of mass at
l/2 from the hinge, inertia about the hinge axis through its centre of
mass), the slider's damping and the gravity. The wall spring is left out.
"""
from __future__ import annotations

import jax.numpy as jnp
import mujoco

from pirem.approx import ApproxModel
from pirem.approx.pendulum import rod_params

SLIDER, HINGE = "slider", "hinge"


def read_params(mj: mujoco.MjModel) -> dict:
    sid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, SLIDER)
    if sid < 0:
        raise KeyError(f"joint '{SLIDER}'")
    pole = rod_params(mj, HINGE)
    return {
        "m_c": float(mj.body_mass[mj.jnt_bodyid[sid]]),
        "m_p": pole["m"],
        "l": pole["l"],
        "I": pole["I"],
        "b": float(mj.dof_damping[mj.jnt_dofadr[sid]]),
        "g": pole["g"],
    }


def forced(p, x, u, Q):
    """xdot for x = [p, p_dot, theta, theta_dot], u: force on the cart in N, Q: (2,) extra
    generalized forces on (slider in N, hinge in N m); u a scalar or the one actuator's (1,)."""
    _, p_dot, theta, theta_dot, u = x[0], x[1], x[2], x[3], jnp.ravel(u)[0]
    s, c = jnp.sin(theta), jnp.cos(theta)
    half = 0.5 * p["m_p"] * p["l"]
    # [[m_c + m_p, half c], [half c, I + m_p l^2 / 4]] @ [p_dd, theta_dd] = rhs
    a11 = p["m_c"] + p["m_p"]
    a12 = half * c
    a22 = p["I"] + 0.25 * p["m_p"] * p["l"] ** 2
    r1 = u + Q[0] - p["b"] * p_dot + half * theta_dot**2 * s
    r2 = Q[1] - half * p["g"] * s
    det = a11 * a22 - a12 * a12
    p_ddot = (a22 * r1 - a12 * r2) / det
    theta_ddot = (a11 * r2 - a12 * r1) / det
    return jnp.stack([p_dot, p_ddot, theta_dot, theta_ddot])


def dynamics(p, x, u):
    """xdot for x = [p, p_dot, theta, theta_dot], u: force on the cart in N."""
    return forced(p, x, u, jnp.zeros(2, dtype=jnp.result_type(x)))


# The paper's cart-pole (Sec. 3): m_c = m_p = 0.5 kg, l = 0.5 m uniform pole, b = 0.1 N s/m.
SEED_PARAMS = {"m_c": 0.5, "m_p": 0.5, "l": 0.5, "I": 0.5 * 0.5**2 / 12.0, "b": 0.1, "g": 9.81}


MODEL = ApproxModel(
    name="cartpole",
    state_names=("p", "p_dot", "theta", "theta_dot"),
    coords=((SLIDER, "pos"), (SLIDER, "vel"), (HINGE, "pos"), (HINGE, "vel")),
    read_params=read_params,
    dynamics=dynamics,
    forced=forced,
    actuated=SLIDER,
    seed_params=SEED_PARAMS,
    slide_joints=(SLIDER,),
)
