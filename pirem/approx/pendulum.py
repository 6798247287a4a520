r"""The paper's approximate pendulum (Sec. 3):

.. math:: \ddot\theta\,(\tfrac14 m l^2 + I) + \tfrac12 m g l \sin\theta = u - b\dot\theta,

θ = 0 hanging down, I the moment of inertia about the midpoint. State
x = [theta, theta_dot] (the paper orders it [θ̇, θ]; we keep positions first).
m, l, I, b and g are read from the MJCF: the body moved by joint ``hinge``
(its mass, its centre of mass at l/2 from the hinge, its inertia about the
hinge axis through the centre of mass), the joint's damping and the gravity.
"""
from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np

from pirem.approx import ApproxModel

JOINT = "hinge"


def rod_params(mj: mujoco.MjModel, joint: str) -> dict:
    """m, l, I, b, g of the rigid body swung by hinge ``joint`` (l = twice the
    distance of its centre of mass from the axis, I about the axis through the
    centre of mass, b the joint damping, g the gravity's magnitude)."""
    jid = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_JOINT, joint)
    if jid < 0:
        raise KeyError(f"joint '{joint}'")
    body = mj.jnt_bodyid[jid]
    axis = mj.jnt_axis[jid]
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, mj.body_iquat[body])
    rot = rot.reshape(3, 3)
    inertia_com = float(axis @ rot @ np.diag(mj.body_inertia[body]) @ rot.T @ axis)
    ipos = mj.body_ipos[body] - mj.jnt_pos[jid]
    r_com = float(np.linalg.norm(ipos - axis * (ipos @ axis)))
    return {
        "m": float(mj.body_mass[body]),
        "l": 2.0 * r_com,
        "I": inertia_com,
        "b": float(mj.dof_damping[mj.jnt_dofadr[jid]]),
        "g": float(np.linalg.norm(mj.opt.gravity)),
    }


def read_params(mj: mujoco.MjModel) -> dict:
    return rod_params(mj, JOINT)


def forced(p, x, u, Q):
    """xdot for x = [theta, theta_dot], u: torque in Nm (a scalar, or the one actuator's (1,)),
    Q: (1,) extra torque on the hinge in Nm."""
    theta, theta_dot, u = x[0], x[1], jnp.ravel(u)[0]
    inertia = 0.25 * p["m"] * p["l"] ** 2 + p["I"]
    torque = u + Q[0] - p["b"] * theta_dot - 0.5 * p["m"] * p["g"] * p["l"] * jnp.sin(theta)
    return jnp.stack([theta_dot, torque / inertia])


def dynamics(p, x, u):
    """xdot for x = [theta, theta_dot], u: torque in Nm."""
    return forced(p, x, u, jnp.zeros(1, dtype=jnp.result_type(x)))


# The paper's pendulum (Sec. 3): a uniform rod, m = 1 kg, l = 1 m, b = 0.01 N m s/rad.
SEED_PARAMS = {"m": 1.0, "l": 1.0, "I": 1.0 / 12.0, "b": 0.01, "g": 9.81}


MODEL = ApproxModel(
    name="pendulum",
    state_names=("theta", "theta_dot"),
    coords=((JOINT, "pos"), (JOINT, "vel")),
    read_params=read_params,
    dynamics=dynamics,
    forced=forced,
    actuated=JOINT,
    seed_params=SEED_PARAMS,
)
