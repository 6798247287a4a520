"""An analytic approximate model checked against the file it is used for (issue 35): a file
whose conventions differ from the model's (the pole up at θ = 0, an axis reversed, a gear of 10)
or whose physics the model lacks is refused in one line that names the likely cause; the
shipped plants agree with their models to rounding."""
import os

import numpy as np
import pytest

from pirem import plant
from pirem.approx import check
from pirem.errors import UserError

ROOT = os.path.join(os.path.dirname(__file__), "..", "models")


def _variant(tmp_path, base: str, *edits) -> str:
    with open(os.path.join(ROOT, base)) as f:
        text = f.read()
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new)
    out = tmp_path / base
    out.write_text(text)
    return str(out)


@pytest.mark.parametrize("path", ["pendulum_wall.xml", "cartpole_spring.xml"])
def test_the_shipped_plants_agree_with_their_models(path):
    p = plant.load(os.path.join(ROOT, path))
    inert = plant.without_unmodeled(p)
    pm = (p.pos_idx, p.pos_adr, p.vel_idx, p.vel_adr)
    x, u = check._states(inert, p.approx, p.task.u_max, np.random.default_rng(1))
    err = check.mismatch(check.model_accelerations(p.approx, p.approx_params, x, u, p.vel_idx),
                         check.mujoco_accelerations(inert, pm, x, u))
    assert np.all(err < 1e-9), err


def test_a_pole_standing_up_at_zero_is_named(tmp_path):
    """dm_control's convention: the pole up at θ = 0 (gravity's torque of the other sign)."""
    path = _variant(tmp_path, "cartpole_spring.xml", ('fromto="0 0 0 0 0 -0.5"', 'fromto="0 0 0 0 0 0.5"'),
                    ('<inertial pos="0 0 -0.25"', '<inertial pos="0 0 0.25"'))
    with pytest.raises(UserError) as e:
        plant.load(path)
    msg = str(e.value)
    assert "\n" not in msg and "joint 'hinge' is at 0 with its pendulum standing up" in msg, msg
    assert "axis is reversed" not in msg and "delivers" not in msg, msg


def test_a_reversed_axis_is_named(tmp_path):
    """The cart-pole's hinge axis reversed against its rail flips the coupling; reversing the rail
    would fix it as well, so both are named. (A lone pendulum's reversed axis is no error: its
    equations are the same in its own angle.)"""
    path = _variant(tmp_path, "cartpole_spring.xml", ('<joint name="hinge" type="hinge" axis="0 -1 0"/>',
                                                      '<joint name="hinge" type="hinge" axis="0 1 0"/>'))
    with pytest.raises(UserError) as e:
        plant.load(path)
    msg = str(e.value)
    assert "joint 'hinge''s axis is reversed" in msg and "or, equally, joint 'slider''s axis is reversed" in msg, msg
    assert "stands up" not in msg, msg
    plant.load(_variant(tmp_path, "pendulum_wall.xml", ('axis="0 1 0" damping', 'axis="0 -1 0" damping')))


def test_a_gear_of_ten_is_named(tmp_path):
    """The analytic models take ctrl as the force; a motor of gear 10 delivers 10 x."""
    path = _variant(tmp_path, "cartpole_spring.xml", ('gear="1" ctrllimited="true" ctrlrange="-10 10"',
                                                      'gear="10" ctrllimited="true" ctrlrange="-1 1"'))
    with pytest.raises(UserError, match=r"delivers 10 x its ctrl \(gear x gain 10\)"):
        plant.load(path)


def test_physics_the_model_lacks_is_a_warning_not_a_refusal(tmp_path):
    """Armature on the hinge (a rotor's inertia the analytic pendulum has no term for), unmarked:
    no change of convention fits, so the load warns and goes on (unmodeled physics is what PI-REM
    learns)."""
    path = _variant(tmp_path, "pendulum_wall.xml", ('damping="0.01"/>', 'damping="0.01" armature="0.2"/>'))
    with pytest.warns(UserWarning, match="no change of convention .* makes it fit; if that is physics"):
        plant.load(path)


def test_a_servo_on_the_analytic_route_is_refused(tmp_path):
    path = _variant(tmp_path, "pendulum_wall.xml", ('<motor name="torque" joint="hinge" gear="1"',
                                                    '<position name="torque" joint="hinge" kp="10"'))
    with pytest.raises(UserError, match="actuator 'torque' is not a motor"):
        plant.load(path)


def test_the_video_labels_the_control_in_the_actuators_units():
    """A motor of gear 10 delivers 10 x its ctrl: the label shows both; a servo's ctrl is a target."""
    import mujoco

    from pirem.actuators import control_label

    xml = ('<mujoco><worldbody><body><joint name="j" type="{t}"/><geom size=".1" mass="1"/></body></worldbody>'
           '<actuator>{a}</actuator></mujoco>')
    motor = mujoco.MjModel.from_xml_string(xml.format(t="slide", a='<motor joint="j" gear="10"/>'))
    servo = mujoco.MjModel.from_xml_string(xml.format(t="hinge", a='<position joint="j" kp="5"/>'))
    assert control_label(motor)(0.65) == "u =  +0.65 ->  +6.50 N"
    assert control_label(servo)(0.65) == "u =  +0.65 rad"


def test_the_log_says_when_pia_does_not_solve_the_approximate_task():
    """pi^a's log line applies the task's success rule to its own trajectory on the approximate
    model: hanging at the start is a miss, named with how far; held at the goal is not."""
    from pirem import search
    from pirem.predict import Nominal

    p = plant.load(os.path.join(ROOT, "pendulum_wall.xml"))
    n = p.horizon + 1
    hanging = Nominal(np.zeros((n, 2)), np.zeros(n - 1))
    up = Nominal(np.tile([np.pi, 0.0], (n, 1)), np.zeros(n - 1))
    assert "does NOT solve the approximate task" in search.pia_verdict(p, hanging, 1.0)
    assert "theta strays 3.14 from the goal" in search.pia_verdict(p, hanging, 1.0)
    assert "meets the success rule" in search.pia_verdict(p, up, 1.0)
