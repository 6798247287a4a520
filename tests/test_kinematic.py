"""The kinematic smoother (pirem.diagnose.kinematic) against MuJoCo's noise-free trajectory."""
import mujoco
import numpy as np

from pirem.diagnose import kinematic


def _recordings(n_rec=4, T=400, dt=0.02, seed=0):
    """The wall pendulum driven by sines (it swings, spins and hits the wall spring), at 50 Hz."""
    m = mujoco.MjModel.from_xml_path("models/pendulum_wall.xml")
    d = mujoco.MjData(m)
    sub = int(round(dt / m.opt.timestep))
    rng = np.random.default_rng(seed)
    out = []
    for rec in range(n_rec):
        mujoco.mj_resetData(m, d)
        d.qpos[0] = rng.uniform(-1.0, 1.0)
        t, q, v = [], [], []
        for k in range(T):
            t.append(d.time), q.append(d.qpos[0]), v.append(d.qvel[0])
            d.ctrl[:] = 3.0 * np.sin(0.7 * (rec + 1) * k * dt)
            for _ in range(sub):
                mujoco.mj_step(m, d)
        out.append((np.array(t), np.array(q), np.array(v)))
    return out


def test_increments_exact_for_a_cubic():
    t = np.linspace(0.0, 1.0, 51)
    v = 1.0 + 2.0 * t - 3.0 * t ** 2 + 0.5 * t ** 3
    q = t + t ** 2 - t ** 3 + 0.125 * t ** 4
    inc = kinematic.increments(t, v)
    # the four-point rule is exact for cubics; the trapezoid at the two ends is not
    np.testing.assert_allclose(inc[1:-1], np.diff(q)[1:-1], rtol=0, atol=1e-13)


def test_smoothed_positions_carry_a_fraction_of_the_noise():
    recs = _recordings()
    rng = np.random.default_rng(1)
    sigma_q, sigma_v = 0.01, 0.01
    noisy_q = [q + sigma_q * rng.standard_normal(len(q)) for _, q, _ in recs]
    noisy_v = [v + sigma_v * rng.standard_normal(len(v)) for _, _, v in recs]
    sm = kinematic.smooth_joint([t for t, _, _ in recs], noisy_q, noisy_v)
    err = np.concatenate([s.q - q for s, (_, q, _) in zip(sm, recs)])
    # the measurement noise is estimated within 10 %, and the smoothed positions' error is under
    # 40 % of it (measured: 0.11) and within a factor 1.5 of the smoother's own std (0.091)
    assert abs(sm[0].sigma_meas - sigma_q) < 0.1 * sigma_q
    rms = float(np.sqrt(np.mean(err ** 2)))
    assert rms < 0.4 * sigma_q
    assert sm[0].sigma_smooth / 1.5 < rms < 1.5 * sm[0].sigma_smooth

