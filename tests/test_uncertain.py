"""pirem.uncertain: the re-planning search's model with the accepted effects' coefficients drawn
from the diagnosis's intervals. References: the point-estimate corrected model (at theta_hat,
to 1e-12), a corrected model built from each draw's coefficients alone (the search's rollouts,
to 1e-10), and the intervals themselves (the draws' spread, to 5 %)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pirem import pia_opt, plant as plants, policy, system, uncertain
from pirem.config import Config, with_overrides
from pirem.discovery import corrected_plant, with_effects
from pirem.effects import from_params
from pirem.errors import UserError
from pirem.replan import search_model
from pirem.search import policy_spread, task_arrays

# a tether as the diagnosis reports it after one 120 N/m rollout (seed 1 of the grid)
SPRING = {"effect": "spring", "joint": "slider", "coordinate": "p",
          "params": {"stiffness": 119.14, "rest_position": -0.0013},
          "interval_95": {"stiffness": [115.56, 124.27], "rest_position": [-0.0068, 0.0026]}}
DAMPING = {"effect": "viscous_damping", "joint": "hinge", "coordinate": "theta",
           "params": {"coefficient": 0.02}, "interval_95": {"coefficient": [0.015, 0.025]}}


def _models(accepted, spread=1.0):
    p = plants.load("cartpole_spring_120")
    cfg = Config()
    corrected = corrected_plant(p, accepted, 1)
    sim = system.for_plant(corrected, cfg.approx_max_substep_s)
    return p, corrected, sim, search_model(p, sim, accepted, with_overrides(cfg, [f"replan.param_spread={spread}"]))


def test_at_the_fitted_coefficients_it_is_the_corrected_model():
    p, _, sim, unc = _models([SPRING, DAMPING])
    assert isinstance(unc, uncertain.Uncertain) and unc != sim and hash(unc) != hash(sim)
    x, u = jnp.asarray(p.task.start) + 0.1, jnp.asarray(3.0)
    np.testing.assert_allclose(np.asarray(unc.step(x, u, jnp.asarray(unc.mean))), np.asarray(sim.step(x, u)),
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(unc.step(x, u)), np.asarray(sim.step(x, u)))


def test_draws_spread_as_the_intervals_say():
    """stiffness std = interval width / 3.92; the rest position (coefficient k * q0) too; the
    damping's; spread scales them; spread 0 or no interval gives the point model back."""
    _, _, sim, unc = _models([SPRING, DAMPING])
    th = np.asarray(unc.draw_coefs(jax.random.PRNGKey(0), 20000))
    np.testing.assert_allclose(th.mean(0), unc.mean, rtol=0.02, atol=2e-3)
    assert np.std(th[:, 0]) == pytest.approx((124.27 - 115.56) / 3.92, rel=0.05)
    assert np.std(th[:, 1] / th[:, 0]) == pytest.approx((0.0026 + 0.0068) / 3.92, rel=0.05)
    assert np.std(th[:, 2]) == pytest.approx(0.01 / 3.92, rel=0.05)
    _, _, _, wide = _models([SPRING], spread=2.0)
    assert np.std(np.asarray(wide.draw_coefs(jax.random.PRNGKey(0), 20000))[:, 0]) == \
        pytest.approx(2 * (124.27 - 115.56) / 3.92, rel=0.05)
    _, _, sim_0, unc_0 = _models([SPRING], spread=0.0)
    assert unc_0 is sim_0
    no_interval = {**SPRING, "interval_95": {}}
    _, _, sim0, unc0 = _models([no_interval])
    assert unc0 is sim0


def test_search_rollouts_are_each_draws_corrected_model():
    """pia_opt.held_out_rollouts on the uncertain model: each draw's trajectory is the closed loop of
    a corrected model built from that draw's coefficients (another code path: approx.with_forces
    through pirem.discovery.with_effects), to 1e-10."""
    p, _, _, unc = _models([SPRING, DAMPING])
    task = task_arrays(p)
    H, n = 25, 3
    params = policy.init_params(jax.random.PRNGKey(2), task.start, policy_spread(p, task), 6, n=2)
    key = jax.random.PRNGKey(7)
    noise_std = np.asarray(p.task.noise_std)
    xs = pia_opt.held_out_rollouts(params, unc, task, H, key, n, 0.05, noise_std, workers=1)
    x0s, noise = pia_opt.start_draws(key, task, n, 0.05, H, noise_std)
    theta = np.asarray(unc.draw_coefs(jax.random.fold_in(key, 2), n))
    assert np.ptp(theta[:, 0]) > 0.5       # the draws differ
    for j in range(n):
        effs = [from_params("spring", "slider", {"stiffness": theta[j, 0], "rest_position": theta[j, 1] / theta[j, 0]}),
                from_params("viscous_damping", "hinge", {"coefficient": theta[j, 2]})]
        alone_sim = system.for_plant(with_effects(p, effs, f"draw{j}", "test"), Config().approx_max_substep_s)
        for r in range(2):
            alone, _ = alone_sim.closed_loop(jax.tree.map(lambda a: a[r], params), x0s[j], H, task.u_max, noise[j])
            np.testing.assert_allclose(xs[r, j], np.asarray(alone), rtol=1e-10, atol=1e-10)


def test_bad_spread_is_one_line_error():
    with pytest.raises(UserError, match="replan_param_spread"):
        with_overrides(Config(), ["replan_param_spread=-1"])


def test_the_draws_do_not_depend_on_the_order_of_the_reported_intervals():
    """The covariance is sampled per parameter in one fixed order, so a report whose interval
    keys come in another order (as a set's iteration order changes with PYTHONHASHSEED from one
    process to the next) gives the same model, bit for bit; and the diagnosis's union of
    intervals keeps its inputs' key order rather than a set's."""
    from pirem.diagnose.refine import union_intervals
    swapped = {**SPRING, "interval_95": dict(reversed(list(SPRING["interval_95"].items())))}
    assert list(swapped["interval_95"]) != list(SPRING["interval_95"])
    a = uncertain.coefficient_spread([SPRING, DAMPING], 1.0)
    b = uncertain.coefficient_spread([swapped, DAMPING], 1.0)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    u = union_intervals({"stiffness": [1.0, 2.0], "rest_position": [0.0, 0.1]},
                        {"rest_position": [-0.1, 0.05], "width": [3.0, 4.0]}, {"stiffness": 0.5})
    assert list(u) == ["stiffness", "rest_position", "width"]
    assert u == {"stiffness": [1.5, 2.5], "rest_position": [-0.1, 0.1], "width": [3.0, 4.0]}


def test_a_derived_models_copy_takes_draws_as_forces_on_the_copy_before_the_correction():
    """A derived (mjcf) plant with derived = jax: the re-planning search's model draws the
    accepted joint springs' coefficients as forces on the copy of the uncorrected MjModel; at
    the fitted coefficients it is the copy of the corrected MjModel (springs in its arrays), to
    1e-9 over one control period, and a draw is another model. An actuator's effect is not
    drawn (it is in the corrected arrays)."""
    p = plants.load("arm2_cable")
    springs = [{"effect": "spring", "joint": j, "coordinate": j, "params": {"stiffness": k, "rest_position": q0},
                "interval_95": {"stiffness": [0.5 * k, 1.5 * k], "rest_position": [q0 - 0.3, q0 + 0.3]}}
               for j, k, q0 in (("shoulder", 2.47, 0.10), ("elbow", 3.19, 0.19))]
    gain = {"effect": "actuator_gain", "joint": "elbow", "actuator": "elbow_motor", "coordinate": "elbow",
            "params": {"gain": 1.1}, "interval_95": {"gain": [1.0, 1.2]}}
    cfg = with_overrides(Config(), ["derived=jax"])
    corrected = corrected_plant(p, springs + [gain], 1)
    sim = system.for_plant(corrected, cfg.approx_max_substep_s, "jax")
    unc = search_model(p, sim, springs + [gain], cfg)
    assert isinstance(unc, uncertain.Uncertain) and len(unc.mean) == 4      # two springs, no gain
    x, u = jnp.array([1.2, 0.3, 0.6, -0.4]), jnp.array([6.0, 1.5])
    np.testing.assert_allclose(np.asarray(unc.step(x, u, jnp.asarray(unc.mean))), np.asarray(sim.step(x, u)),
                               rtol=1e-9, atol=1e-9)
    th = np.asarray(unc.draw_coefs(jax.random.PRNGKey(1), 2))
    assert np.max(np.abs(np.asarray(unc.step(x, u, jnp.asarray(th[0]))) - np.asarray(sim.step(x, u)))) > 1e-4
    on_mujoco = system.for_plant(corrected, cfg.approx_max_substep_s, "mujoco")
    assert search_model(p, on_mujoco, springs, cfg) is on_mujoco          # MuJoCo itself takes no draws


# one fitted effect of every force kind the search draws, on the cart-pole's joints
EVERY_FORCE_KIND = {
    "spring": ("slider", {"stiffness": 50.0, "rest_position": 0.01}),
    "unilateral_spring": ("slider", {"stiffness": 400.0, "position": 0.02, "side": "above"}),
    "viscous_damping": ("hinge", {"coefficient": 0.02}),
    "coulomb_friction": ("slider", {"force": 0.3}),
    "quadratic_drag": ("hinge", {"coefficient": 0.01}),
    "actuator_gain": ("slider", {"gain": 0.8}),
    "constant_force": ("slider", {"force": 0.5}),
    "deadzone": ("slider", {"width": 1.0, "fraction": 1.0}),
}


def test_every_drawn_effect_is_nothing_at_zero_coefficients():
    """The re-plan's continuation (pirem.warm.continuation) grows the accepted effects from
    nothing by scaling their drawn coefficients: at 0 the search's model must be the model
    without them, for every force kind of the registry (to 1e-12), and at the fitted ones the
    corrected model."""
    from pirem.effects import KINDS

    drawn = {n for n, k in KINDS.items() if uncertain.drawn(n) and k.in_approx}
    assert drawn == set(EVERY_FORCE_KIND), "add the new kind to EVERY_FORCE_KIND"
    p = plants.load("cartpole_spring_120")
    before = system.for_plant(p, Config().approx_max_substep_s)
    x, u = jnp.asarray([0.05, -0.3, 0.4, 1.0]), jnp.asarray(4.0)
    for kind, (joint, params) in EVERY_FORCE_KIND.items():
        intervals = {k: [0.9 * v, 1.1 * v] for k, v in params.items()
                     if k not in uncertain.SHAPE_PARAMS and isinstance(v, float)}
        entry = {"effect": kind, "joint": joint, "params": params, "interval_95": intervals}
        _, _, sim, unc = _models([entry])
        assert isinstance(unc, uncertain.Uncertain), kind
        zero = jnp.zeros(len(unc.mean))
        np.testing.assert_allclose(np.asarray(unc.step(x, u, zero)), np.asarray(before.step(x, u)),
                                   rtol=1e-12, atol=1e-12, err_msg=kind)
        np.testing.assert_allclose(np.asarray(unc.step(x, u, jnp.asarray(unc.mean))), np.asarray(sim.step(x, u)),
                                   rtol=1e-12, atol=1e-12, err_msg=kind)
        # as the search draws them: the shape parameters (nl) as inputs after the coefficients
        drawn_theta = np.asarray(unc.draw_coefs(jax.random.PRNGKey(0), 3))
        shapes = [e.nl for e in unc.effects if e.nl is not None]
        assert drawn_theta.shape == (3, len(unc.mean) + len(shapes)), kind
        np.testing.assert_array_equal(drawn_theta[:, len(unc.mean):], np.broadcast_to(shapes, (3, len(shapes))))
        off = np.asarray(unc.scaled_coefs(drawn_theta, 0.0))[0]
        np.testing.assert_allclose(np.asarray(unc.step(x, u, jnp.asarray(off))), np.asarray(before.step(x, u)),
                                   rtol=1e-12, atol=1e-12, err_msg=kind)
        fitted = np.concatenate([np.asarray(unc.mean), shapes])
        np.testing.assert_allclose(np.asarray(unc.step(x, u, jnp.asarray(fitted))), np.asarray(sim.step(x, u)),
                                   rtol=1e-12, atol=1e-12, err_msg=kind)
        assert not np.allclose(np.asarray(sim.step(x, u)), np.asarray(before.step(x, u))), kind


def test_two_fits_of_one_correction_lower_to_one_program():
    """The search's programs on a corrected model take the fitted values as inputs (the drawn
    coefficients and the shape parameters after them, Uncertain.draw_coefs), so two runs' fits
    of one correction lower to the same program, which the persistent compilation cache then
    holds for both: the success-rate rollouts' StableHLO is compared as text."""
    p = plants.load("cartpole_spring_120")
    task = task_arrays(p)

    def lowered(stiffness, position, friction):
        entries = [{"effect": "unilateral_spring", "joint": "slider",
                    "params": {"stiffness": stiffness, "position": position, "side": "above"},
                    "interval_95": {"stiffness": [0.9 * stiffness, 1.1 * stiffness]}},
                   {"effect": "coulomb_friction", "joint": "hinge", "params": {"force": friction},
                    "interval_95": {"force": [0.9 * friction, 1.1 * friction]}}]
        _, _, _, unc = _models(entries)
        assert isinstance(unc, uncertain.Uncertain)
        key = jax.random.PRNGKey(0)
        params = policy.init_params(key, task.start, policy_spread(p, task), 4, n=2)
        x0s, noise, theta = pia_opt.simulated_draws(unc, key, task, 3, 0.05, 5, np.asarray(p.task.noise_std))
        return pia_opt.restart_rollouts.lower(params, unc, task, x0s, 5, noise, theta).as_text()

    a, b = lowered(400.0, 0.02, 0.3), lowered(650.0, -0.04, 0.1)
    assert a == b
