"""What a run of Algorithm 1 holds: the method (chosen once), what is fixed once lines 1-2 are
done (:class:`Setup`), and what one real rollout hands to the next (:class:`LoopState`). The
phases that change them are :mod:`pirem.loop` and, after a failed rollout, :mod:`pirem.replan`.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from pirem import dataset, plant as plants, runs
from pirem.config import Config
from pirem.predict import Nominal
from pirem.types import Gaussian, PolicyParams, TaskArrays


class Method(NamedTuple):
    """What differs between PI-REM and the baselines, chosen once per run.

    name: as on the command line; uses_pia: the first rollout is pi^a's (else random
    controls, and the policy search starts from a random RBF policy); residual: the GP
    learns the residual of eq. (7) (else the full dynamics); data(traj, nominal) -> (X, Y):
    Algorithm 1's line 5; model(setup, post) -> the prediction lines 7-10 improve the policy on
    (:class:`pirem.learn.Residual` or :class:`pirem.learn.Dynamics`)."""

    name: str
    uses_pia: bool
    residual: bool
    data: Callable
    model: Callable


class Setup(NamedTuple):
    """Fixed for a whole run once lines 1-2 are done."""

    plant: plants.Plant
    cfg: Config
    method: Method
    rundir: runs.RunDir
    sim: object                  # the approximate model (pirem.system)
    task: TaskArrays
    nominal: Nominal | None      # pi^a's (x^a, u^a); None for PILCO
    start: Gaussian              # the prediction's start: Delta x_0 (PI-REM) or x_0 (PILCO)
    first_policy: Callable       # the controller of rollout 1: pi^a, or random controls
    simulation_time: float       # s spent finding pi^a (line 1)
    label: str
    discover: bool = False       # diagnose failed rollouts and correct the approximate model
    wall0: float = 0.0           # time.perf_counter() at the run's start, less the wall time carried over
    runner: Callable | None = None   # pirem.loop.run: how a derived model's search runs PILCO in simulation
    real: object = None          # the real system rollouts run on (pirem.episode.System)
    real_spec: str = "mjcf"      # ... as --real names it (pirem.real)
    pia_restarts: object = None  # line 1's final restarts, stacked (a re-plan's second continuation starts there)


class LoopState(NamedTuple):
    """What one rollout hands to the next."""

    params: PolicyParams         # the policy of the next rollout
    prediction: object           # its predicted trajectory (None before any data)
    X: np.ndarray | None         # every rollout's GP data so far
    Y: np.ndarray | None
    learn_times: dict            # GP fit and policy optimisation seconds that produced params
    learning_time: float         # their sum over the run
    rows: tuple                  # the metrics rows of the rollouts done
    solved: bool
    trajs: tuple = ()            # the real rollouts learned from (their data: Method.data, current nominal)
    effects: tuple = ()          # the discovery.Accepted effects in the approximate model
    discovery_time: float = 0.0  # s of diagnosis (learning time)
    replan_time: float = 0.0     # s of re-planning pi^a on corrected models (simulation time)
    gp_from: int = 0             # the GP learns from trajs[gp_from:] (replan.keep_data false: since the re-plan)


def all_data(setup: Setup, trajs):
    """Line 5 over every rollout so far, against the current nominal: (X, Y), or (None, None)."""
    X = Y = None
    for tr in trajs:
        X, Y = dataset.append(X, Y, setup.method.data(tr, setup.nominal))
    return X, Y



def with_prior_mean(cfg: Config, method: Method, sim, nominal: Nominal | None) -> Nominal | None:
    """pi^a's nominal with the residual GP's prior mean (``gp.prior_mean``): the approximate model's
    linearisation along it (``linearized``, or ``auto`` on a differentiable model; PI-REM only), or
    as it is (``zero``: eq. 7)."""
    mode = cfg.gp.prior_mean
    if nominal is None or not method.residual or mode == "zero" or (mode == "auto" and not sim.differentiable):
        return nominal
    return sim.linearized(nominal)
