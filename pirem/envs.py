"""Every plant as a ``gymnasium.Env``, so other RL libraries run on the same MJCF plants.

    import pirem.envs
    env = pirem.envs.make("models/pendulum_wall.xml")      # any plant file
    env = gymnasium.make("pirem/PendulumWall-v0")           # the shipped plants, registered

An episode is one rollout of the plant's task, exactly as :func:`pirem.plant.rollout`
runs it: the start state (optionally perturbed), ``ctrl_dt`` per step (MuJoCo substeps
at the MJCF timestep, the action held), ``horizon_s / ctrl_dt`` steps, then
``truncated``. Observations are the approximate model's state columns read from
MuJoCo's qpos/qvel plus the plant's measurement noise (``noise=False`` for the true
state); the true state is in ``info["x_true"]``. The action is the actuators' controls
(one per actuator, each in its ``[-u_max, u_max]``, in its physical unit: N m or N for a
motor). The reward is minus the saturating cost of eq. (10) of the true state after the step, so the return is
-sum_{t=1..N} c(x_t) (eq. 1 without the start state's term, which no action changes).
``info["success"]`` at the last step applies the plant's success rule. A state that
turns NaN or explodes terminates the episode (``info["status"]`` says why).
"""
from __future__ import annotations

import gymnasium
import jax
import mujoco
import numpy as np
from gymnasium import spaces

from pirem import plant as plants
from pirem.cost import saturating_cost

REGISTERED = {
    "pirem/PendulumWall-v0": "models/pendulum_wall.xml",
    "pirem/PendulumWall200-v0": "models/pendulum_wall_200.xml",
    "pirem/PendulumWall500-v0": "models/pendulum_wall_500.xml",
    "pirem/CartpoleSpring-v0": "models/cartpole_spring.xml",
    "pirem/CartpoleSpring50-v0": "models/cartpole_spring_50.xml",
    "pirem/CartpoleSpring120-v0": "models/cartpole_spring_120.xml",
    "pirem/ArmFriction-v0": "models/arm_friction.xml",
    "pirem/Arm2Cable-v0": "models/arm2_cable.xml",
}


class PlantEnv(gymnasium.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, path: str, noise: bool = True, start_std: float = 0.0, render_mode: str | None = None,
                 width: int = 640, height: int = 480):
        self.plant = plants.load(path)
        task = self.plant.task
        d = len(self.plant.state_names)
        self.observation_space = spaces.Box(-np.inf, np.inf, (d,), np.float64)
        self.action_space = spaces.Box(-task.u_max.astype(np.float32), task.u_max.astype(np.float32), (task.n_u,),
                                       np.float32)
        self.noise, self.start_std = noise, float(start_std)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r}: only 'rgb_array' is supported")
        self.render_mode, self._size, self._renderer = render_mode, (width, height), None
        self.data = mujoco.MjData(self.plant.model)
        self._goal = np.asarray(task.goal, float)
        self._width = np.broadcast_to(np.asarray(task.cost_width, float), (d,))
        self._saturating_cost = jax.jit(saturating_cost)
        self._t, self._xs = 0, []

    # the task's pieces
    def _cost(self, x):
        """c(x) of eq. (10), :func:`pirem.cost.saturating_cost` (NumPy in, a float out)."""
        return float(self._saturating_cost(x, self._goal, self._width))

    def _observe(self, x):
        if not self.noise:
            return x.copy()
        return x + self.plant.task.noise_std * self.np_random.standard_normal(len(x))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        mj = self.plant.model
        mujoco.mj_resetData(mj, self.data)
        x0 = np.array(self.plant.task.start, float)
        if options and "x0" in options:
            x0 = np.asarray(options["x0"], float)
        elif self.start_std > 0:
            x0 = x0 + self.start_std * self.np_random.standard_normal(len(x0))
        self.plant.set_state(self.data, x0)
        mujoco.mj_forward(mj, self.data)
        self._t = 0
        x = self.plant.state(self.data)
        self._xs = [x]
        return self._observe(x), {"x_true": x, "t": 0.0}

    def step(self, action):
        u = plants.controls(action, self.plant.task.u_max)
        plants.advance(self.plant.model, self.data, u, self.plant.n_substeps)
        self._t += 1
        x = self.plant.state(self.data)
        t = self._t * self.plant.task.ctrl_dt
        why = plants.diverged(x, t)
        info = {"x_true": x, "t": t, "status": why or "ok"}
        if why:
            obs = np.nan_to_num(x, nan=0.0, posinf=1e3, neginf=-1e3)
            return obs, -1.0, True, False, info
        self._xs.append(x)
        truncated = self._t >= self.plant.horizon
        if truncated:
            n = len(self._xs)
            traj = plants.Trajectory(np.arange(n) * self.plant.task.ctrl_dt, np.array(self._xs), np.array(self._xs),
                                     np.zeros(n - 1), np.zeros((0,)), "ok")
            info["success"] = plants.succeeded(self.plant, traj)
        return self._observe(x), -self._cost(x), False, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            mj = self.plant.model
            mj.vis.global_.offwidth = max(int(mj.vis.global_.offwidth), self._size[0])
            mj.vis.global_.offheight = max(int(mj.vis.global_.offheight), self._size[1])
            self._renderer = mujoco.Renderer(mj, height=self._size[1], width=self._size[0])
        cam = "side" if mujoco.mj_name2id(self.plant.model, mujoco.mjtObj.mjOBJ_CAMERA, "side") >= 0 else -1
        self._renderer.update_scene(self.data, camera=cam)
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def make(path: str, **kwargs) -> PlantEnv:
    """The plant at ``path`` (any MJCF file with a pirem task) as a gymnasium environment."""
    return PlantEnv(path, **kwargs)


def _horizon_steps(path: str) -> int:
    """horizon_s / ctrl_dt read from the file's <custom> block as text (no MuJoCo compile:
    registering the shipped plants at import stays cheap; ``make`` loads the plant)."""
    import xml.etree.ElementTree as ET

    nums = {e.get("name"): float(e.get("data")) for e in ET.parse(path).iter("numeric")
            if e.get("name") in ("pirem.horizon_s", "pirem.ctrl_dt")}
    return int(round(nums["pirem.horizon_s"] / nums["pirem.ctrl_dt"]))


def _register():
    ships = plants.shipped()
    for env_id, rel in REGISTERED.items():
        name = rel[len("models/"):-len(".xml")]
        if env_id not in gymnasium.registry and name in ships:
            gymnasium.register(env_id, entry_point="pirem.envs:PlantEnv", kwargs={"path": ships[name]},
                               max_episode_steps=_horizon_steps(ships[name]))


_register()
