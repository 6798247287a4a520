"""pirem.envs: every plant as a gymnasium.Env (env_checker, registered ids, and the episode
against pirem.plant.rollout on the same MuJoCo model)."""
import glob
import os

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import pirem.envs as envs
from pirem import plant as plants
from pirem.errors import UserError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MODELS = sorted(glob.glob(os.path.join(ROOT, "models", "*.xml")))


@pytest.mark.parametrize("path", MODELS, ids=os.path.basename)
def test_every_model_passes_the_gymnasium_env_checker(path):
    env = envs.make(path)
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    obs2, _ = env.reset(seed=3)
    assert np.array_equal(obs, obs2) and env.observation_space.contains(obs)


def test_shipped_plants_are_registered():
    assert set(envs.REGISTERED) <= set(gymnasium.registry)
    for env_id, rel in envs.REGISTERED.items():
        env = gymnasium.make(env_id)
        assert env.unwrapped.plant.path.endswith(rel)
        assert env.spec.max_episode_steps == env.unwrapped.plant.horizon
        env.close()


@pytest.mark.parametrize("rel", ["models/pendulum_wall.xml", "models/cartpole_spring.xml"])
def test_an_episode_is_a_rollout_of_the_task(rel):
    """Zero-noise episode under a fixed control sequence: the true states equal
    pirem.plant.rollout's under the same controls, the episode truncates after
    horizon steps, and the return is -sum_t c(x_t) over the states after each step."""
    path = os.path.join(ROOT, rel)
    env = envs.make(path, noise=False)
    p = plants.load(path)
    us = 0.7 * p.task.u_max * np.sin(np.arange(p.horizon) * 0.9)
    obs, info = env.reset(seed=0)
    xs, ret, steps, last = [info["x_true"]], 0.0, 0, {}
    for u in us:
        obs, r, term, trunc, last = env.step(np.array([u], np.float32))
        xs.append(last["x_true"])
        ret += r
        steps += 1
        assert not term
        if trunc:
            break
    assert steps == p.horizon and trunc and "success" in last
    it = iter(np.asarray(us, np.float32).astype(float))
    traj = plants.rollout(p, lambda x: next(it), np.random.default_rng(0), noise=False)
    np.testing.assert_allclose(np.array(xs), traj.x_true, atol=1e-12)
    cost = 1 - np.exp(-0.5 * np.sum(((traj.x_true[1:] - p.task.goal) / p.task.cost_width) ** 2, axis=1))
    assert ret == pytest.approx(-cost.sum(), rel=1e-9)
    assert last["success"] == plants.succeeded(p, traj)


def test_a_bad_plant_path_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="no such file"):
        envs.make(str(tmp_path / "nope.xml"))
