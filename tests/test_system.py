"""pirem.system: the two kinds of approximate model answer the same calls alike. The analytic
pendulum and the MuJoCo simulation of the same plant with its wall made inert integrate the
same ODE (RK4 vs MuJoCo's RK4 at 0.5 ms), so the one is the other's independent reference:
open-loop states, closed-loop rollouts, the model plus an extra force law, and the
sensitivity of a step to a generalized force (autodiff vs finite differences through MuJoCo)."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pirem import plant as plants, policy, system

PLANT = "models/pendulum_wall.xml"


@pytest.fixture(scope="module")
def pair():
    p = plants.load(PLANT)
    analytic = system.for_plant(p, 0.004)
    free = dataclasses.replace(p, derived=plants.without_unmodeled(p), derived_marks="wall")
    simulated = system.for_plant(free, 0.004, "mujoco")
    assert isinstance(analytic, system.Analytic) and isinstance(simulated, system.Simulated)
    assert analytic.differentiable and not simulated.differentiable
    return p, analytic, simulated


def test_open_loop_agrees(pair):
    """Same controls, same start: |d theta| < 1e-3 rad over 4 s (as tests/test_plants.py)."""
    p, a, s = pair
    us = 0.8 * p.task.u_max * np.sin(2.1 * np.arange(p.horizon) * p.task.ctrl_dt)
    xa, xs = np.asarray(a.open_loop([0.1, 0.0], us)), np.asarray(s.open_loop([0.1, 0.0], us))
    assert xa.shape == xs.shape == (p.horizon + 1, 2)
    assert np.abs(xa[:, 0] - xs[:, 0]).max() < 1e-3


def test_rollout_and_nominal_agree(pair):
    p, a, s = pair
    params = policy.init_params(jax.random.PRNGKey(3), jnp.zeros(2), jnp.array([1.0, 4.0]), 10)
    xa, ua = a.rollout(params, p.task.start, p.horizon, p.task.u_max)
    xs, us = s.rollout(params, p.task.start, p.horizon, p.task.u_max)
    assert np.abs(np.asarray(xa) - xs).max() < 1e-3 and np.abs(np.asarray(ua) - us).max() < 1e-2
    nom = s.nominal(params, p.task.start, p.horizon, p.task.u_max)
    np.testing.assert_array_equal(np.asarray(nom.xa), xs)


def test_with_forces_agree(pair):
    """A spring -k (theta - 1) added to both kinds: the same open-loop states again, to 1e-3 rad and
    5e-3 rad/s (MuJoCo holds qfrc_applied over each 0.5 ms step, an error first order in it:
    3.7e-3 rad/s at most over 4 s here, against 4e-4 rad in the angle)."""
    p, a, s = pair
    k = 2.0
    a2 = a.with_forces("test-spring", lambda x, u: jnp.array([-k * (x[0] - 1.0)]))
    s2 = s.with_forces("test-spring", lambda x, u: np.array([-k * (x[0] - 1.0)]))
    us = np.zeros(p.horizon)
    xa, xs = np.asarray(a2.open_loop([0.0, 0.0], us)), np.asarray(s2.open_loop([0.0, 0.0], us))
    assert np.abs(xa[:, 0] - xs[:, 0]).max() < 1e-3 and np.abs(xa[:, 1] - xs[:, 1]).max() < 5e-3
    assert np.abs(xa - np.asarray(a.open_loop([0.0, 0.0], us))).max() > 0.1, "the spring must act"


@pytest.mark.parametrize("x,u", [([0.3, -1.0], 1.0), ([2.0, 3.0], -4.0)])
def test_force_sensitivity_autodiff_matches_mujoco_differences(pair, x, u):
    """d x_{t+1} / d Q over one control period: autodiff through RK4 vs central differences
    through MuJoCo, to 1 % of the largest entry (the two integrators differ at that level
    far less; the differences' truncation error is O(h^2) with h = 1e-4 N m)."""
    _, a, s = pair
    ga, gs = a.force_sensitivity(np.array(x), u), s.force_sensitivity(np.array(x), u)
    assert ga.shape == gs.shape == (2, 1)
    np.testing.assert_allclose(ga, gs, atol=1e-2 * np.abs(ga).max())
    # and the analytic one against its own finite differences
    h = 1e-5
    ends = [np.asarray(a.with_forces(f"const{sgn}", lambda x_, u_, q=sgn * h: jnp.array([q])).step(
        jnp.asarray(x, jnp.float64), u)) for sgn in (1.0, -1.0)]
    np.testing.assert_allclose(ga[:, 0], (ends[0] - ends[1]) / (2 * h), rtol=1e-6, atol=1e-9)


def test_corrections_with_one_tag_and_other_values_are_other_compiled_models():
    """A corrected model is a static argument of jit: two corrections tagged alike (the same
    name, e.g. 'cartpole+after01' in two runs in one process) but with other effect values must
    not share compiled code (they did: a later run's re-plan used the first run's tether)."""
    from pirem import plant as plants
    from pirem.discovery import corrected_plant
    from pirem.policy import init_params
    from pirem.search import task_arrays

    p = plants.load("models/cartpole_spring.xml")
    task = task_arrays(p)
    params = init_params(jax.random.PRNGKey(0), task.start, jnp.ones(4), 10)
    spring = lambda k: [{"effect": "spring", "joint": "slider", "params": {"stiffness": k, "rest_position": 0.0}}]  # noqa: E731
    sims = [system.for_plant(corrected_plant(p, spring(k), 1), 0.02) for k in (25.0, 120.0)]
    assert sims[0].name == sims[1].name and sims[0] != sims[1]
    ends = [np.asarray(s.nominal(params, task.start, 20, task.u_max).xa[-1]) for s in sims]
    alone = [np.asarray(system.for_plant(corrected_plant(p, spring(120.0), 1), 0.02).nominal(
        params, task.start, 20, task.u_max).xa[-1])]
    assert np.abs(ends[0] - ends[1]).max() > 1e-3
    np.testing.assert_array_equal(ends[1], alone[0])


def test_linearization_along_the_nominal_is_the_steps_jacobian(pair):
    """Analytic.linearized: [A_t - I, B_t] along pi^a's nominal equals central differences of
    step (1e-6) to 1e-6 relative; the residual data then subtract L_t (Delta x_t, Delta u_t)."""
    from pirem import dataset

    p, analytic, _ = pair
    params = policy.init_params(jax.random.PRNGKey(3), jnp.asarray(p.task.start), jnp.array([3.0, 6.0]), 6)
    nom = analytic.linearized(analytic.nominal(params, p.task.start, 8, p.task.u_max))
    assert nom.lin.shape == (8, 2, 3)
    eps = 1e-6
    for t in (0, 3, 7):
        x, u = np.asarray(nom.xa[t]), np.asarray(nom.ua[t])
        cols = []
        for k in range(3):
            e = np.zeros(3)
            e[k] = eps
            f = lambda v: np.asarray(analytic.step(jnp.asarray(x + v[:2]), jnp.asarray(u + v[2:])))
            cols.append((f(e) - f(-e)) / (2 * eps))
        fd = np.stack(cols, 1) - np.eye(2, 3)
        np.testing.assert_allclose(np.asarray(nom.lin[t]), fd, rtol=1e-6, atol=1e-8)
    traj = plants.rollout(p, policy.controller(params, p.task.u_max), np.random.default_rng(0), horizon=8)
    X0, Y0 = dataset.residual_data(traj, nom._replace(lin=None))
    X1, Y1 = dataset.residual_data(traj, nom)
    dx, du = X0[:, 3:5], X0[:, 5:]
    np.testing.assert_allclose(Y0 - Y1, np.einsum("tij,tj->ti", np.asarray(nom.lin), np.c_[dx, du]), atol=1e-12)
    assert np.array_equal(X0, X1)
