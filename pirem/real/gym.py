"""A Gymnasium environment as the real system (:class:`pirem.episode.System`).

The task file says how to read it::

    [real]
    system = "gymnasium:Pendulum-v1"
    make = { g = 10.0 }                       # optional: keyword arguments of gymnasium.make
    [real.state]                              # x from the observation obs, one expression each
    theta = "arctan2(-obs[1], -obs[0])"
    theta_dot = "obs[2]"
    [real.place]                              # optional: put the environment at the start state
    attribute = "state"                       # env.unwrapped.state = [values], from x0's coordinates
    values = ["theta - pi", "theta_dot"]

Hinge angles are unwrapped (each read is taken within pi of the one before, the first within pi
of the start), so an angle that passes +-pi in the observation's atan2 stays continuous. Without
``[real.place]`` a rollout starts wherever ``reset`` puts the environment, and that state is the
rollout's x_0. The control period must be a whole number of the environment's ``dt`` (the action
is held that many steps); u is the action, so ``u_max`` must lie within the action space. A
terminated episode ends the rollout (it is learned from); the environment's own time limit must
cover the horizon.
"""
from __future__ import annotations

import importlib

import numpy as np

from pirem import episode, taskfile
from pirem.errors import UserError
from pirem.real import expr


class GymSystem:
    exact = True   # a simulator's own states: the rollout adds the task's measurement noise

    def __init__(self, env, state_map, place, plant, repeat: int, seed: int, spec: str):
        self.env, self.state_map, self.place, self.plant = env, state_map, place, plant
        self.repeat, self.seed, self.spec, self.x, self.t = repeat, seed, spec, None, 0.0

    @classmethod
    def make(cls, plant, kind: str, name: str, seed: int, spec: str) -> "GymSystem":
        table = taskfile.real_table(plant.path) if plant.model is None else {}
        where = f"--real {spec}"
        if "state" not in table:
            raise UserError(f"{where}: a Gymnasium environment needs a state map: the task file's [real.state] "
                            f"table, one expression of obs per state coordinate ({', '.join(plant.state_names)})")
        env = _make(kind, name, table.get("make", {}), where)
        state_map = _state_map(table["state"], plant, where)
        obs, _ = env.reset(seed=seed)
        place = _place(table.get("place"), plant, env, where)
        repeat = _repeat(env, plant, where)
        limit = getattr(env.spec, "max_episode_steps", None) if env.spec is not None else None
        if limit is not None and limit < repeat * plant.horizon:
            raise UserError(f"{where}: the environment's time limit is {limit} steps; the horizon needs "
                            f"{repeat * plant.horizon}: shorten horizon_s or add max_episode_steps to [real] make")
        _check_actions(env, plant, where)
        system = cls(env, state_map, place, plant, repeat, seed, spec)
        system.exact = bool(table.get("exact", True))
        system.read(obs, plant.task.start)   # the map fits the observation, or one line now
        return system

    def read(self, obs, near) -> np.ndarray:
        """x from an observation, hinge angles unwrapped to within pi of ``near``."""
        try:
            x = np.array([expr.evaluate(tree, {"obs": np.asarray(obs, np.float64)}) for _, tree in self.state_map])
        except expr.ExprError as err:
            raise UserError(f"--real {self.spec}: the state map does not fit the observation "
                            f"(shape {np.shape(obs)}): {err}") from None
        for i in self.plant.angle_idx:
            x[i] += 2 * np.pi * np.round((near[i] - x[i]) / (2 * np.pi))
        return x

    def reset(self, x0: np.ndarray) -> np.ndarray:
        obs, _ = self.env.reset(seed=None)
        self.t = 0.0
        if self.place is None:
            self.x = self.read(obs, x0)
            return self.x
        attr, values = self.place
        env_x = {n: v for n, v in zip(self.plant.state_names, x0)}
        setattr(self.env.unwrapped, attr, np.array([expr.evaluate(t, env_x) for t in values]))
        self.x = np.array(x0, dtype=np.float64)
        return self.x

    def step(self, u: np.ndarray) -> tuple[np.ndarray, float]:
        a = np.asarray(u, dtype=self.env.action_space.dtype).reshape(self.env.action_space.shape)
        for _ in range(self.repeat):
            obs, _, terminated, truncated, _ = self.env.step(a)
            if terminated or truncated:
                raise episode.Ended(f"the environment {'terminated' if terminated else 'truncated'} the "
                                    f"episode at t={self.t + self.plant.task.ctrl_dt:.3f}s")
        self.t += self.plant.task.ctrl_dt
        self.x = self.read(obs, self.x)
        return self.x, self.t

    def stop(self) -> None:
        """A simulated environment needs no stopping between episodes."""

    def trace(self) -> np.ndarray:
        return np.zeros((0, 0))

    def close(self) -> None:
        """The environment's own resources released (pirem.real.close, at the end of a run)."""
        self.env.close()


def _make(kind: str, name: str, kwargs, where: str):
    import gymnasium

    if not isinstance(kwargs, dict):
        raise UserError(f"{where}: [real] make must be a table of keyword arguments, e.g. make = {{ g = 10.0 }}")
    if kind == "gymnasium":
        try:
            return gymnasium.make(name, **kwargs)
        except gymnasium.error.Error as err:
            raise UserError(f"{where}: {type(err).__name__}: {str(err).splitlines()[0]}") from None
        except TypeError as err:
            raise UserError(f"{where}: [real] make: {err}") from None
    try:
        factory = getattr(importlib.import_module(kind), name)
    except (ImportError, AttributeError) as err:
        raise UserError(f"{where}: no factory '{name}' in module '{kind}' ({type(err).__name__}); pass "
                        f"gymnasium:ID or MODULE:FACTORY") from None
    env = factory(**kwargs)
    if not all(hasattr(env, k) for k in ("reset", "step", "action_space")):
        raise UserError(f"{where}: {kind}.{name}() did not return a Gymnasium environment")
    return env


def _state_map(table, plant, where: str):
    names = plant.state_names
    if not isinstance(table, dict) or set(table) != set(names):
        got = ", ".join(table) if isinstance(table, dict) else type(table).__name__
        raise UserError(f"{where}: [real.state] must give each state coordinate ({', '.join(names)}) one "
                        f"expression of obs; it has {got or 'none'}")
    out = []
    for n in names:
        try:
            tree = expr.compile_expr(table[n])
        except expr.ExprError as err:
            raise UserError(f"{where}: [real.state] {n}: {err}") from None
        if expr.names(tree) - {"obs"}:
            raise UserError(f"{where}: [real.state] {n} reads {', '.join(sorted(expr.names(tree) - {'obs'}))}; "
                            f"a state map reads only obs")
        out.append((n, tree))
    return out


def _place(table, plant, env, where: str):
    if table is None:
        return None
    attr, values = (table.get("attribute"), table.get("values")) if isinstance(table, dict) else (None, None)
    if not isinstance(attr, str) or not isinstance(values, list) or not hasattr(env.unwrapped, attr):
        raise UserError(f"{where}: [real.place] needs attribute = NAME (an attribute of env.unwrapped) and "
                        f"values = [expressions of {', '.join(plant.state_names)}]")
    trees = []
    for v in values:
        try:
            tree = expr.compile_expr(v)
        except expr.ExprError as err:
            raise UserError(f"{where}: [real.place] values: {err}") from None
        odd = expr.names(tree) - set(plant.state_names)
        if odd:
            raise UserError(f"{where}: [real.place] value '{v}' reads {', '.join(sorted(odd))}; it may read "
                            f"the state's coordinates {', '.join(plant.state_names)}")
        trees.append(tree)
    return attr, trees


def _repeat(env, plant, where: str) -> int:
    dt = getattr(env.unwrapped, "dt", None)
    if dt is None:
        return 1
    k = plant.task.ctrl_dt / float(dt)
    if abs(k - round(k)) > 1e-6 or round(k) < 1:
        raise UserError(f"{where}: ctrl_dt {plant.task.ctrl_dt} is not a whole number of the environment's "
                        f"dt {float(dt):g}; make it a multiple")
    return int(round(k))


def _check_actions(env, plant, where: str) -> None:
    space = env.action_space
    lo, hi = np.ravel(getattr(space, "low", [-np.inf])), np.ravel(getattr(space, "high", [np.inf]))
    if int(np.prod(space.shape or (1,))) != plant.task.n_u:
        raise UserError(f"{where}: the action space {space} has {int(np.prod(space.shape or (1,)))} entries; "
                        f"the task has {plant.task.n_u} control(s) (u_max)")
    if np.any(plant.task.u_max > hi + 1e-9) or np.any(-plant.task.u_max < lo - 1e-9):
        raise UserError(f"{where}: u_max {list(plant.task.u_max)} exceeds the action space [{lo}, {hi}]; "
                        f"lower u_max in the task file")
