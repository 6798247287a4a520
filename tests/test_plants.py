"""The MJCF plants against the analytic approximate model, and the wall's effect."""
import glob
import re

import jax.numpy as jnp
import numpy as np
import pytest

from pirem import approx, plant as plants

MODELS = sorted(glob.glob("models/*.xml"))
PENDULUMS = ["models/pendulum_wall.xml", "models/pendulum_wall_200.xml", "models/pendulum_wall_500.xml"]
CARTPOLES = ["models/cartpole_spring.xml", "models/cartpole_spring_50.xml", "models/cartpole_spring_120.xml"]


@pytest.mark.parametrize("path", MODELS)
def test_every_model_loads_with_a_task_and_a_camera(path):
    """Every file in models/: loads, has a camera and a task, and its joints, actuator, cameras
    and tendons are named (the state columns, the controls and the marks refer to names)."""
    import mujoco

    p = plants.load(path)
    assert p.model.ncam >= 1
    assert p.n_substeps >= 1 and p.horizon >= 10
    assert p.task.u_max.shape == (p.model.nu,) and np.all(p.task.u_max > 0)
    for obj, n in ((mujoco.mjtObj.mjOBJ_JOINT, p.model.njnt), (mujoco.mjtObj.mjOBJ_ACTUATOR, p.model.nu),
                   (mujoco.mjtObj.mjOBJ_CAMERA, p.model.ncam), (mujoco.mjtObj.mjOBJ_TENDON, p.model.ntendon)):
        assert all(mujoco.mj_id2name(p.model, obj, i) for i in range(n)), (path, obj)


@pytest.mark.parametrize("path", PENDULUMS[:2])
def test_plant_without_wall_follows_the_analytic_model(path):
    """4 s of a fixed torque sequence (piecewise constant, held for ctrl_dt):
    MuJoCo (RK4 at the MJCF timestep) and the analytic ODE (RK4, 4 ms substeps)
    agree to |dtheta| < 1e-3 rad. Both integrate the same ODE accurately, so
    what remains is modelling mismatch, which must be absent without the wall."""
    p = plants.load(path)
    mj = plants.without_unmodeled(p)
    dt = p.task.ctrl_dt
    n = int(round(4.0 / dt))
    t = np.arange(n) * dt
    us = 0.8 * p.task.u_max * np.sin(2.1 * t) * np.cos(0.7 * t)
    it = iter(us)
    traj = plants.rollout(p, lambda x: next(it), np.random.default_rng(0), noise=False, model=mj,
                          x0=np.array([0.1, 0.0]))
    traj_n = len(traj.u)
    xa = approx.open_loop(p.approx, p.approx_params, jnp.array([0.1, 0.0]), jnp.asarray(us[:traj_n]),
                          dt, max(1, int(round(dt / 0.004))))
    assert traj_n == n
    err = np.abs(np.asarray(xa[:, 0]) - traj.x_true[:, 0])
    assert err.max() < 1e-3, err.max()


def test_short_horizon_plants_also_match_over_4s():
    """Same check for the 2 s plant: step MuJoCo by hand for the full 4 s."""
    import mujoco

    p = plants.load("models/pendulum_wall_500.xml")
    mj = plants.without_unmodeled(p)
    data = mujoco.MjData(mj)
    data.qpos[0] = 0.1
    dt, n_sub = p.task.ctrl_dt, p.n_substeps
    n = int(round(4.0 / dt))
    us = 0.8 * p.task.u_max * np.sin(2.1 * np.arange(n) * dt)
    thetas = [data.qpos[0]]
    for u in us:
        data.ctrl[0] = u
        for _ in range(n_sub):
            mujoco.mj_step(mj, data)
        thetas.append(data.qpos[0])
    xa = approx.open_loop(p.approx, p.approx_params, jnp.array([0.1, 0.0]), jnp.asarray(us), dt, 4)
    assert np.max(np.abs(np.asarray(xa[:, 0]) - np.array(thetas))) < 1e-3


@pytest.mark.parametrize("path", PENDULUMS)
def test_wall_spring_is_one_sided_and_has_the_stated_stiffness(path):
    """Beyond the wall face the torque is -k r^2 (theta - theta_w); before it, zero."""
    import mujoco

    p = plants.load(path)
    data = mujoco.MjData(p.model)
    tid = mujoco.mj_name2id(p.model, mujoco.mjtObj.mjOBJ_TENDON, "wall_spring")
    k = p.model.tendon_stiffness[tid]
    r = p.model.wrap_prm[p.model.tendon_adr[tid]]
    theta_w = p.model.tendon_lengthspring[tid, 1] / r
    for theta, expected in [(theta_w - 0.1, 0.0), (theta_w + 0.05, -k * r**2 * 0.05)]:
        data.qpos[0], data.qvel[0] = theta, 0.0
        mujoco.mj_forward(p.model, data)
        np.testing.assert_allclose(data.qfrc_passive[0], expected, atol=1e-9)
    assert k in (100.0, 200.0, 500.0)


def test_success_rule_uses_the_last_second_and_wraps_angles():
    p = plants.load("models/pendulum_wall.xml")
    t = np.arange(41) * 0.1
    x = np.zeros((41, 2))
    x[:, 0] = -np.pi + 0.1                 # within 0.2 of +pi modulo 2 pi
    tr = plants.Trajectory(t, x, x, np.zeros(40), np.zeros((1, 1)), "ok")
    assert plants.succeeded(p, tr)
    x2 = x.copy()
    x2[35, 0] = 2.5                          # one excursion inside the last second
    assert not plants.succeeded(p, tr._replace(x_true=x2))
    x3 = x.copy()
    x3[20, 0] = 0.0                          # before the last second: irrelevant
    assert plants.succeeded(p, tr._replace(x_true=x3))


@pytest.mark.parametrize("path", CARTPOLES)
def test_cartpole_without_tether_follows_the_analytic_model(path):
    """The seed's two cart-pole equations against MuJoCo with the spring taken out:
    4 s of a fixed force sequence from [0.1, 0, 0.2, 0], every state coordinate
    within 1e-4 (m, m/s, rad, rad/s). The MJCF's cart and pole are the paper's:
    m_c = m_p = 0.5 kg, l = 0.5 m, b = 0.1 N s/m."""
    p = plants.load(path)
    assert p.state_names == ("p", "p_dot", "theta", "theta_dot")
    assert p.approx_params["m_c"] == 0.5 and p.approx_params["m_p"] == 0.5
    np.testing.assert_allclose([p.approx_params["l"], p.approx_params["b"]], [0.5, 0.1])
    np.testing.assert_allclose(p.approx_params["I"], 0.5 * 0.5**2 / 12)
    mj = plants.without_unmodeled(p)
    dt = p.task.ctrl_dt
    n = int(round(4.0 / dt))
    t = np.arange(n) * dt
    us = 0.8 * p.task.u_max * np.sin(2.1 * t) * np.cos(0.7 * t)
    x0 = np.array([0.1, 0.0, 0.2, 0.0])
    import mujoco
    data = mujoco.MjData(mj)
    p.set_state(data, x0)
    xs = [p.state(data)]
    for u in us:
        data.ctrl[0] = u
        for _ in range(p.n_substeps):
            mujoco.mj_step(mj, data)
        xs.append(p.state(data))
    xa = approx.open_loop(p.approx, p.approx_params, jnp.asarray(x0), jnp.asarray(us), dt,
                          max(1, int(round(dt / 0.004))))
    err = np.abs(np.asarray(xa) - np.array(xs)).max(0)
    assert np.all(err < 1e-4), err


@pytest.mark.parametrize("path,k,u_max,dt,T", [(CARTPOLES[0], 25, 10, 0.1, 4), (CARTPOLES[1], 50, 15, 0.1, 4),
                                               (CARTPOLES[2], 120, 15, 0.05, 2)])
def test_cartpole_tether_is_a_linear_spring_relaxed_at_zero(path, k, u_max, dt, T):
    """The tether pulls the cart with -k p along the rail, both ways, whatever the pole does;
    the task is the paper's (Table 2)."""
    import mujoco

    p = plants.load(path)
    data = mujoco.MjData(p.model)
    for pos, theta in [(0.0, 0.0), (0.4, 1.0), (-0.7, 2.5), (1.2, -3.0)]:
        p.set_state(data, np.array([pos, 0.0, theta, 0.0]))
        mujoco.mj_forward(p.model, data)
        np.testing.assert_allclose(data.qfrc_passive[p.vel_adr[0]], -k * pos, atol=1e-9)
    assert (p.task.u_max, p.task.ctrl_dt, p.task.horizon_s) == (u_max, dt, T)
    np.testing.assert_allclose(p.task.start, 0)
    np.testing.assert_allclose(p.task.goal, [0, 0, np.pi, 0])


@pytest.mark.parametrize("path", MODELS)
def test_the_goal_can_be_held_under_u_max(path):
    """A necessary condition for the task to be solvable: at the goal (at rest) the force the
    actuator must supply to hold it (gravity, springs, the wall) is within u_max, and every
    unactuated joint is in equilibrium there."""
    import mujoco

    p = plants.load(path)
    d = mujoco.MjData(p.model)
    x = np.array(p.task.goal, float)
    x[list(p.vel_idx)] = 0.0
    p.set_state(d, x)
    mujoco.mj_forward(p.model, d)
    need = d.qfrc_bias - d.qfrc_passive            # what the actuators must supply, per dof
    act_dofs = [p.model.jnt_dofadr[p.model.actuator_trnid[a, 0]] for a in range(p.model.nu)]
    for a, dof in enumerate(act_dofs):             # each actuator drives its own joint here
        assert abs(need[dof]) <= p.task.u_max[a] * abs(p.model.actuator_gear[a, 0]) + 1e-9, need
    others = np.delete(need, act_dofs)
    assert np.all(np.abs(others) < 1e-6), others


def test_pia_bounds_parse_and_penalise_only_outside(tmp_path):
    """pirem.pia_bounds: coord:bound items on the state names; the pi^a search's penalty is
    BOUND_WEIGHT * (excess / bound)^2 per step outside |x| <= bound and exactly 0 inside."""
    from pirem import pia_opt
    from pirem.errors import UserError

    src = open("models/cartpole_spring_50.xml", encoding="utf-8").read()
    good = src.replace('<text name="pirem.success"', '<text name="pirem.pia_bounds" data="p:0.3"/>\n    <text name="pirem.success"')
    (tmp_path / "b.xml").write_text(good)
    assert plants.load(str(tmp_path / "b.xml")).task.pia_bounds == {"p": 0.3}
    for bad, msg in [("q:0.3", "names 'q', which is not a state"), ("p:-1", "must be a positive number"),
                     ("p:x", "is not coord:value")]:
        (tmp_path / "c.xml").write_text(good.replace('data="p:0.3"', f'data="{bad}"'))
        with pytest.raises(UserError, match=msg):
            plants.load(str(tmp_path / "c.xml"))
    bound = jnp.array([0.3, jnp.inf])
    xs = jnp.array([[0.2, 100.0], [-0.45, -5.0], [0.6, 0.0]])
    want = pia_opt.BOUND_WEIGHT * ((0.15 / 0.3) ** 2 + (0.3 / 0.3) ** 2)
    np.testing.assert_allclose(pia_opt.bound_penalty(xs, bound), want, rtol=1e-12)
    assert float(pia_opt.bound_penalty(xs[:1], bound)) == 0.0


@pytest.mark.parametrize("path", MODELS)
def test_the_task_line_names_every_coordinate_and_no_shipped_goal_contradicts_its_rule(path):
    """The run's first line gives each coordinate's start and goal in the state's order and the
    success rule; no shipped plant gets a note."""
    p = plants.load(path)
    lines = plants.describe_task(p)
    assert len(lines) == 1, lines
    assert all(f"{n} " in lines[0] for n in p.state_names) and "success:" in lines[0]


def test_a_goal_written_in_another_order_gets_a_note(tmp_path):
    """arm2_cable with its goal written as positions then velocities (1.6, 0.9, 0, 0 for
    shoulder, elbow, ...): the state's order is shoulder, shoulder_dot, elbow, elbow_dot, so the
    goal asks the held shoulder to turn at 0.9 rad/s, and the note says so and names the order."""
    src = open("models/arm2_cable.xml").read()
    goal = re.search(r'<numeric name="pirem.goal" data="([^"]*)"/>', src)
    assert goal and np.allclose(np.array(goal.group(1).split(), float), [1.6, 0, 0.9, 0]), "the test's premise"
    bad = tmp_path / "arm.xml"
    bad.write_text(src.replace(goal.group(0), '<numeric name="pirem.goal" data="1.6 0.9 0 0"/>'))
    lines = plants.describe_task(plants.load(str(bad)))
    assert len(lines) == 2 and lines[1].startswith("note: the goal's shoulder_dot is 0.9")
    assert "(shoulder, shoulder_dot, elbow, elbow_dot)" in lines[1]


def test_a_derived_plants_limited_joints_bound_the_pia_search(tmp_path):
    """The derived copy has no joint limits, so a limited joint whose range holds 0 bounds the
    search at min(-lo, hi) (the rail of -1.5 .. 2 m: 1.5), the task line says so, a bound the
    file gives (pirem.pia_bounds) wins, and a range without 0 bounds nothing."""
    src = open("models/cartpole_spring_mjcf.xml").read()
    limited = src.replace('<joint name="slider" type="slide" axis="1 0 0" damping="0.1"/>',
                          '<joint name="slider" type="slide" axis="1 0 0" damping="0.1" limited="true" range="-1.5 2"/>')
    assert limited != src, "the test's premise"
    assert plants.load("models/cartpole_spring_mjcf.xml").task.pia_bounds == {}
    (tmp_path / "a.xml").write_text(limited)
    p = plants.load(str(tmp_path / "a.xml"))
    assert p.task.pia_bounds == {"slider": 1.5}
    assert "pi^a's search keeps slider within +-1.5" in plants.describe_task(p)[0]
    own = limited.replace("<custom>", '<custom>\n    <text name="pirem.pia_bounds" data="slider:1.0"/>')
    (tmp_path / "b.xml").write_text(own)
    assert plants.load(str(tmp_path / "b.xml")).task.pia_bounds == {"slider": 1.0}
    (tmp_path / "c.xml").write_text(limited.replace('range="-1.5 2"', 'range="0.5 2"'))
    assert plants.load(str(tmp_path / "c.xml")).task.pia_bounds == {}
