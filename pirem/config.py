"""Run settings: frozen dataclass defaults, then ``--set key=value`` overrides.

The task itself (start, goal, dt, horizon, cost width, noise, u_max) lives in
the plant's MJCF file; this holds what the learner does with it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from pirem.errors import UserError


@dataclass(frozen=True)
class Config:
    seed: int = 0
    max_rollouts: int = 10          # real rollouts, pi^a's first one included
    n_basis: int = 30               # RBF policy centers (eq. 9)
    # pi^a on the approximate model (Algorithm 1, line 1)
    pia_restarts: int = 8           # random policies optimised at once (vmapped)
    pia_iters: int = 250            # Adam steps per stage of the cost-width schedule
    pia_lr: float = 0.03
    pia_attempts: int = 3           # fresh batches of restarts while pi^a fails the approximate task
    pia_starts: int = 8             # start states averaged over, N(start, pia_start_std^2)
    pia_start_std: float = 0.05
    # the cost-width continuation (multiples of sigma_c, widest first) of the pi^a search, and of
    # a policy search whose expected return starts saturated; --set width_schedule=4,2,1
    width_schedule: tuple = (4.0, 2.0, 1.0)
    approx_max_substep_s: float = 0.02  # RK4 substep of the approximate model
    pia_sim_rollouts: int = 15      # derived ('mjcf') models: PILCO rollouts on the simulated model for pi^a
    # discovery (pirem.discovery): after a failed rollout, diagnose, correct f^a, re-plan pi^a.
    # auto: on for the methods that start from pi^a on an analytic model with pirem, off otherwise
    discover: str = "auto"          # auto | on | off
    # the re-planning search (successive halving over the width schedule's stages): random
    # policies optimised in each stage, the best on fresh draws going on, and Adam steps per stage
    replan_restarts: tuple = (64, 16, 8)
    replan_iters: tuple = (250, 250, 500)
    replan_noise: bool = True       # the re-planning search sees the plant's measurement noise
    replan_starts: int = 16         # its simulated rollouts averaged over (pia_starts: line 1's)
    # the restart kept: the highest success rate (the plant's rule) over this many simulated
    # rollouts on the corrected model with the real rollouts' start spread and noise
    replan_success_draws: int = 64
    replan_success_target: float = 0.8  # below this rate, another batch (up to replan_attempts)
    replan_attempts: int = 3        # full batches at most
    # first a probe batch of a quarter the restarts (its own random policies); the full
    # batches only if it falls short of the target
    replan_probe: bool = True
    # the kept policy, unless it already succeeds in every judged rollout, polished: this many
    # Adam steps at the task's width averaged over replan_polish_starts simulated rollouts (fresh
    # draws), then the polished and the unpolished one judged on other fresh draws and the one
    # that succeeds more often kept; 0: no polish (the sixth session's search)
    replan_polish_iters: int = 300
    replan_polish_starts: int = 64
    replan_polish_lr: float = 0.01
    # the search's and the success rate's simulated rollouts each draw the accepted effects'
    # coefficients from their 95 % intervals, the std this times (interval width / 3.92);
    # 0: the point estimate only (pirem.uncertain)
    replan_param_spread: float = 1.0
    replan_keep_data: bool = True   # after a re-plan the GP keeps the earlier rollouts (re-expressed
                                    # against the new nominal); false: it learns only from those after
    # the ablation "re-planning search, no discovery": pi^a's own search (line 1) is the
    # re-planning one (replan_restarts, replan_iters, replan_noise, the success-rate choice)
    pia_robust: bool = False
    # residual GP (line 6)
    gp_steps: int = 100             # L-BFGS steps of evidence maximisation
    gp_min_capacity: int = 64       # dataset capacity, doubled as data grows
    gp_max_points: int = 128        # the largest full GP; beyond it, the sparse GP's inducing points
    gp_sparse: bool = True          # past gp_max_points: FITC over all data (False: a full GP on a subset)
    # policy improvement (lines 7-10)
    policy_iters: int = 300         # Adam steps per rollout
    policy_lr: float = 0.01
    # where each improvement starts: "latest", the policy of the rollout just run (the paper), or
    # "best", the policy of the real rollout with the lowest cost so far (a worse one is discarded)
    improve_from: str = "latest"
    # starting points of each improvement: the policy above and improve_restarts - 1 perturbations
    # of it (centers moved by improve_restart_spread policy lengthscales, pseudo-targets by as
    # much), optimised together (vmapped, 4 per program, a thread per core), the lowest expected
    # return kept; 1: the paper's single start
    improve_restarts: int = 1
    improve_restart_spread: float = 0.1
    # evaluation after success
    eval_rollouts: int = 10
    eval_start_std: float = 0.05
    noise: bool = True              # measurement noise w on the real plant
    progress: bool = True           # progress bars during long optimisations


def from_dict(d: dict) -> Config:
    """The Config a run recorded in its config.json ('config'); keys this version does not
    know are ignored; a known key of the wrong type is a UserError (a damaged config.json)."""
    out = {}
    for f in dataclasses.fields(Config):
        if f.name not in d:
            continue
        v, default = d[f.name], f.default
        v = tuple(v) if isinstance(v, list) else v
        ok = isinstance(v, type(default)) and (isinstance(v, bool) == isinstance(default, bool)) or \
            isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool)
        if not ok:
            raise UserError(f"config.json: setting '{f.name}' is {v!r}, not a {type(default).__name__}; the run's "
                            f"config.json is damaged: restore it, or start a new run")
        out[f.name] = float(v) if isinstance(default, float) else v
    cfg = Config(**out)
    return with_overrides(cfg, [])   # the same range checks as --set


def _coerce(name: str, typ, text: str):
    if typ is tuple or typ == "tuple":
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise UserError(f"--set {name}={text}: expected comma-separated numbers, e.g. 4,2,1") from None
        if not values or any(not v > 0 for v in values):
            raise UserError(f"--set {name}={text}: expected positive numbers, e.g. 4,2,1")
        return values
    if typ is str or typ == "str":
        return text
    if typ is bool or typ == "bool":
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise UserError(f"--set {name}={text}: expected true or false")
    try:
        return (int if typ in (int, "int") else float)(text)
    except ValueError:
        raise UserError(f"--set {name}={text}: expected a number") from None


def with_overrides(cfg: Config, items: list[str]) -> Config:
    """Apply ``key=value`` strings to a Config; unknown keys are a UserError."""
    fields = {f.name: f.type for f in dataclasses.fields(Config)}
    changes = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise UserError(f"--set {item}: expected key=value, e.g. --set policy_iters=500")
        if key not in fields:
            raise UserError(f"--set {key}: unknown setting; known: {', '.join(fields)}")
        changes[key] = _coerce(key, fields[key], value)
    cfg = dataclasses.replace(cfg, **changes)
    if cfg.discover not in ("auto", "on", "off"):
        raise UserError(f"--set discover={cfg.discover}: expected auto, on or off")
    if cfg.improve_from not in ("latest", "best"):
        raise UserError(f"--set improve_from={cfg.improve_from}: expected latest or best")
    for key in ("max_rollouts", "n_basis", "pia_restarts", "pia_iters", "pia_starts", "gp_steps",
                "policy_iters", "gp_min_capacity", "pia_attempts", "gp_max_points", "pia_sim_rollouts",
                "replan_attempts", "replan_starts", "replan_polish_starts", "improve_restarts"):
        if getattr(cfg, key) < 1:
            raise UserError(f"--set {key}={getattr(cfg, key)}: must be at least 1")
    if not 0 <= cfg.replan_success_draws <= 4096:
        raise UserError(f"--set replan_success_draws={cfg.replan_success_draws}: must be between 0 (choose by "
                        f"return) and 4096")
    if not 0.0 <= cfg.replan_success_target <= 1.0:
        raise UserError(f"--set replan_success_target={cfg.replan_success_target}: must be a rate in [0, 1]")
    if not 0.0 <= cfg.replan_param_spread <= 10.0:
        raise UserError(f"--set replan_param_spread={cfg.replan_param_spread}: must be between 0 (the point "
                        f"estimate only) and 10 (times the intervals' std)")
    if not 0.0 < cfg.improve_restart_spread <= 10.0:
        raise UserError(f"--set improve_restart_spread={cfg.improve_restart_spread}: must be in (0, 10] (policy "
                        f"lengthscales), e.g. 0.1")
    if cfg.replan_polish_iters < 0:
        raise UserError(f"--set replan_polish_iters={cfg.replan_polish_iters}: must be 0 (no polish) or more")
    if not cfg.replan_polish_lr > 0:
        raise UserError(f"--set replan_polish_lr={cfg.replan_polish_lr}: must be a positive step size, e.g. 0.01")
    n = len(cfg.width_schedule)
    for key in ("replan_restarts", "replan_iters"):
        v = getattr(cfg, key)
        if len(v) != n or any(x != int(x) or x < 1 for x in v):
            raise UserError(f"--set {key}={','.join(f'{x:g}' for x in v)}: expected {n} whole numbers >= 1, one "
                            f"per stage of width_schedule ({','.join(f'{w:g}' for w in cfg.width_schedule)})")
    if any(b > a for a, b in zip(cfg.replan_restarts, cfg.replan_restarts[1:])):
        raise UserError(f"--set replan_restarts={','.join(f'{x:g}' for x in cfg.replan_restarts)}: the restarts "
                        f"may only shrink from one stage to the next, e.g. 64,16,8")
    return dataclasses.replace(cfg, replan_restarts=tuple(int(x) for x in cfg.replan_restarts),
                               replan_iters=tuple(int(x) for x in cfg.replan_iters))
