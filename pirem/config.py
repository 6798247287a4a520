"""Run settings: a frozen :class:`Config` of frozen groups, one per phase of Algorithm 1, then
``--set group.key=value`` overrides (:func:`with_overrides`).

The task itself (start, goal, dt, horizon, cost width, noise, u_max) lives in the plant's MJCF
file; this holds what the learner does with it. Each group is the keyword object its phase
takes and checks its own fields (``__post_init__``), so a bad value is refused where it is
defined, with a one-line :class:`pirem.errors.UserError`:

======== ===================================================== =====================================
group    phase                                                 read by
======== ===================================================== =====================================
(top)    the run: seed, rollouts, policy size, noise, discovery :mod:`pirem.loop`
pia      Algorithm 1, line 1: pi^a on the approximate model    :func:`pirem.search.pia_search`
replan   the re-planning search on a corrected model           :func:`pirem.search.replan_search`
gp       line 6: the residual GP                               :func:`pirem.dataset.fit_gp`
improve  lines 7-10: the policy improvement                    :func:`pirem.loop.improve`
eval     the evaluation after success                          :func:`pirem.loop.evaluate`
======== ===================================================== =====================================

The flat spellings of earlier releases (``--set pia_restarts=4``, ``policy_iters``, ...) still
work, with a one-line deprecation note (:data:`FLAT`); a run directory's flat config.json
resumes as it was written.
"""
from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field

from pirem.errors import UserError

# The cost-width continuation (multiples of sigma_c, widest first) of the pi^a search, the
# re-planning search and a policy improvement whose expected return starts saturated.
WIDTH_SCHEDULE = (4.0, 2.0, 1.0)


def _at_least(group: str, obj, names, low) -> None:
    for name in names:
        v = getattr(obj, name)
        if v < low:
            raise UserError(f"--set {group + '.' if group else ''}{name}={v}: must be at least {low}")


def _within(group: str, name: str, v, lo, hi, what: str, open_low: bool = False) -> None:
    if not ((lo < v) if open_low else (lo <= v)) or not v <= hi:
        raise UserError(f"--set {group}.{name}={v}: {what}")


@dataclass(frozen=True)
class Pia:
    """Algorithm 1, line 1: pi^a by gradient descent through the approximate model."""

    restarts: int = 8               # random policies optimised at once (vmapped)
    iters: int = 250                # Adam steps per stage of the cost-width schedule
    lr: float = 0.03
    attempts: int = 3               # fresh batches of restarts while pi^a fails the approximate task
    starts: int = 8                 # start states averaged over, N(start, start_std^2)
    start_std: float = 0.05
    sim_rollouts: int = 15          # derived ('mjcf') models: PILCO rollouts on the simulated model for pi^a
    # the ablation "re-planning search, no discovery": line 1's search is the re-planning one
    robust: bool = False

    def __post_init__(self):
        _at_least("pia", self, ("restarts", "iters", "attempts", "starts", "sim_rollouts"), 1)


@dataclass(frozen=True)
class Replan:
    """The re-planning search on a corrected model: successive halving over the width
    schedule's stages, the restart kept the one that succeeds most often in simulated rollouts
    with the real ones' start spread and noise, then polished (:func:`pirem.search.polish`)."""

    restarts: tuple = (64, 16, 8)   # random policies in each stage; the best on fresh draws go on
    iters: tuple = (250, 250, 500)  # Adam steps per stage
    lr: float = 0.03
    start_std: float = 0.05         # its simulated rollouts' start spread, N(start, start_std^2)
    noise: bool = True              # the search sees the plant's measurement noise
    starts: int = 16                # simulated rollouts averaged over
    success_draws: int = 64         # simulated rollouts the success rate is read from (0: by return)
    success_target: float = 0.8     # below this rate, another batch (up to attempts)
    attempts: int = 3               # full batches at most
    probe: bool = True              # first a batch of a quarter the restarts; full ones if it falls short
    # a re-plan's first try, before any random policy: the policy so far and warm - 1
    # perturbations of it (centers by warm_jitter lengthscales, targets by warm_jitter),
    # warm_iters Adam steps at the task's own width; at success_target no random batch runs
    warm: int = 8                   # 0: none
    warm_iters: int = 250
    warm_jitter: float = 0.1
    warm_check: int = 100           # judged after this many steps first: it stops there at success_target,
                                    # or below a quarter of it where a continuation can follow (0: not)
    # where the warm start falls short: the same policies with the new effects grown in from
    # nothing, in this many steps of continuation_iters Adam steps each (pirem.warm.continuation)
    continuation: int = 10          # 0: none
    continuation_iters: int = 100
    continuation_starts: int = 8    # the simulated rollouts its steps average over (the last: starts)
    continuation_attempts: int = 2  # tries while it falls short; the second from line 1's other restarts
    # the kept policy, unless it already succeeds in every judged rollout, polished: this many
    # Adam steps at the task's width over polish_starts fresh simulated rollouts, then the
    # polished and the unpolished one judged on other fresh draws; 0: no polish
    polish_iters: int = 300
    polish_starts: int = 64
    polish_lr: float = 0.01
    polish_rounds: int = 2          # a polish that raised the rate, still short of the target, goes on (other draws)
    # the simulated rollouts draw the accepted effects' coefficients from their 95 % intervals,
    # the std this times (interval width / 3.92); 0: the point estimate only (pirem.uncertain)
    param_spread: float = 1.0
    keep_data: bool = True          # the GP keeps the earlier rollouts after a re-plan (re-expressed
                                    # against the new nominal); false: only those after it

    def __post_init__(self):
        _at_least("replan", self, ("attempts", "starts", "polish_starts", "polish_rounds"), 1)
        _at_least("replan", self, ("warm", "warm_iters", "warm_check", "continuation"), 0)
        _at_least("replan", self, ("continuation_iters", "continuation_starts", "continuation_attempts"), 1)
        _within("replan", "warm_jitter", self.warm_jitter, 0.0, 10.0, "must be between 0 and 10")
        _within("replan", "success_draws", self.success_draws, 0, 4096,
                "must be between 0 (choose by return) and 4096")
        _within("replan", "success_target", self.success_target, 0.0, 1.0, "must be a rate in [0, 1]")
        _within("replan", "param_spread", self.param_spread, 0.0, 10.0,
                "must be between 0 (the point estimate only) and 10 (times the intervals' std)")
        if self.polish_iters < 0:
            raise UserError(f"--set replan.polish_iters={self.polish_iters}: must be 0 (no polish) or more")
        for name in ("polish_lr", "lr"):
            if not getattr(self, name) > 0:
                raise UserError(f"--set replan.{name}={getattr(self, name)}: must be a positive step size")
        for name in ("restarts", "iters"):   # whole numbers, one per stage: checked by Config
            v = getattr(self, name)
            if all(x == int(x) and x >= 1 for x in v):
                object.__setattr__(self, name, tuple(int(x) for x in v))
        if any(b > a for a, b in zip(self.restarts, self.restarts[1:])):
            raise UserError(f"--set replan.restarts={_csv(self.restarts)}: the restarts may only shrink from one "
                            f"stage to the next, e.g. 64,16,8")


@dataclass(frozen=True)
class GP:
    """Algorithm 1, line 6: the residual GP."""

    steps: int = 100                # L-BFGS steps of evidence maximisation
    min_capacity: int = 64          # dataset capacity, doubled as data grows
    max_points: int = 128           # the largest full GP; beyond it, the sparse GP's inducing points
    sparse: bool = True             # past max_points: FITC over all data (False: a full GP on a subset)
    # PI-REM's residual GP's prior mean: "zero" (eq. 7, the paper), or "linearized", the
    # approximate model's linearisation along the nominal, L_t (Delta x_t, Delta u_t), so the GP
    # learns what it leaves (a differentiable approximate model: analytic, or derived = jax);
    # "auto": linearized where the approximate model is differentiable, zero where it is not
    prior_mean: str = "auto"

    def __post_init__(self):
        _at_least("gp", self, ("steps", "min_capacity", "max_points"), 1)
        if self.prior_mean not in ("auto", "zero", "linearized"):
            raise UserError(f"--set gp.prior_mean={self.prior_mean}: expected auto, zero or linearized")


@dataclass(frozen=True)
class Improve:
    """Algorithm 1, lines 7-10: the policy improvement after each real rollout."""

    iters: int = 300                # Adam steps per rollout
    lr: float = 0.01
    # where each improvement starts: "latest", the policy of the rollout just run (the paper), or
    # "best", the policy of the real rollout with the lowest cost so far
    start: str = "latest"
    # the policy above and restarts - 1 perturbations of it (centers moved by restart_spread
    # policy lengthscales, pseudo-targets by as much), optimised together, the lowest expected
    # return kept; 1: the paper's single start
    restarts: int = 1
    restart_spread: float = 0.1

    def __post_init__(self):
        _at_least("improve", self, ("iters", "restarts"), 1)
        if self.start not in ("latest", "best"):
            raise UserError(f"--set improve.start={self.start}: expected latest or best")
        _within("improve", "restart_spread", self.restart_spread, 0.0, 10.0,
                "must be in (0, 10] (policy lengthscales), e.g. 0.1", open_low=True)


@dataclass(frozen=True)
class Eval:
    """The evaluation after success: rollouts not counted as experience."""

    rollouts: int = 10
    start_std: float = 0.05         # their start states, N(start, start_std^2 I)

    def __post_init__(self):
        _at_least("eval", self, ("rollouts",), 0)


@dataclass(frozen=True)
class Config:
    seed: int = 0
    max_rollouts: int = 10          # real rollouts, pi^a's first one included
    n_basis: int = 30               # RBF policy centers (eq. 9)
    noise: bool = True              # measurement noise w on the real plant
    progress: bool = True           # progress bars during long optimisations
    # discovery (pirem.discovery): after a failed rollout, diagnose, correct f^a, re-plan pi^a.
    # auto: on for pirem, off for the baselines
    discover: str = "auto"          # auto | on | off
    # the cost-width continuation of every policy search (pi^a, re-plan, a saturated improvement)
    width_schedule: tuple = WIDTH_SCHEDULE
    approx_max_substep_s: float = 0.02  # RK4 substep of the approximate model
    # a derived (mjcf) approximate model: jax, its differentiable copy where the file allows it
    # (the analytic route's searches; MuJoCo where it does not: contacts, constraints, muscles);
    # mujoco, MuJoCo itself (PILCO in simulation for pi^a)
    derived: str = "jax"            # jax | mujoco
    pia: Pia = field(default_factory=Pia)
    replan: Replan = field(default_factory=Replan)
    gp: GP = field(default_factory=GP)
    improve: Improve = field(default_factory=Improve)
    eval: Eval = field(default_factory=Eval)

    def __post_init__(self):
        _at_least("", self, ("max_rollouts", "n_basis"), 1)
        if self.discover not in ("auto", "on", "off"):
            raise UserError(f"--set discover={self.discover}: expected auto, on or off")
        if self.derived not in ("jax", "mujoco"):
            raise UserError(f"--set derived={self.derived}: expected jax or mujoco")
        if not self.width_schedule or any(not w > 0 for w in self.width_schedule):
            raise UserError(f"--set width_schedule={self.width_schedule}: expected positive numbers, e.g. 4,2,1")
        n = len(self.width_schedule)
        for name in ("restarts", "iters"):
            v = getattr(self.replan, name)
            if len(v) != n or any(x != int(x) or x < 1 for x in v):
                raise UserError(f"--set replan.{name}={_csv(v)}: expected {n} whole numbers >= 1, one per stage of "
                                f"width_schedule ({_csv(self.width_schedule)})")


GROUPS = {"pia": Pia, "replan": Replan, "gp": GP, "improve": Improve, "eval": Eval}

# the flat names of earlier releases -> group.key (the pi^a search's learning rate and start
# spread were also the re-planning search's: their flat names set both)
FLAT = {**{f"pia_{k}": (f"pia.{k}",) for k in ("restarts", "iters", "attempts", "starts", "sim_rollouts", "robust")},
        "pia_lr": ("pia.lr", "replan.lr"), "pia_start_std": ("pia.start_std", "replan.start_std"),
        **{f"replan_{f.name}": (f"replan.{f.name}",) for f in dataclasses.fields(Replan)
           if f.name not in ("lr", "start_std")},
        **{f"gp_{f.name}": (f"gp.{f.name}",) for f in dataclasses.fields(GP)},
        "policy_iters": ("improve.iters",), "policy_lr": ("improve.lr",), "improve_from": ("improve.start",),
        "improve_restarts": ("improve.restarts",), "improve_restart_spread": ("improve.restart_spread",),
        "eval_rollouts": ("eval.rollouts",), "eval_start_std": ("eval.start_std",)}


def _csv(v) -> str:
    return ",".join(f"{x:g}" for x in v)


def _fields(cls) -> dict:
    return {f.name: f for f in dataclasses.fields(cls)}


def known_keys() -> list[str]:
    """Every ``--set`` key, group.key for the groups' fields."""
    top = [k for k in _fields(Config) if k not in GROUPS]
    return top + [f"{g}.{k}" for g, cls in GROUPS.items() for k in _fields(cls)]


def _coerce(name: str, default, text: str):
    if isinstance(default, tuple):
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise UserError(f"--set {name}={text}: expected comma-separated numbers, e.g. 4,2,1") from None
        if not values or any(not v > 0 for v in values):
            raise UserError(f"--set {name}={text}: expected positive numbers, e.g. 4,2,1")
        return values
    if isinstance(default, str):
        return text
    if isinstance(default, bool):
        if text.lower() in ("1", "true", "yes", "on"):
            return True
        if text.lower() in ("0", "false", "no", "off"):
            return False
        raise UserError(f"--set {name}={text}: expected true or false")
    try:
        return (int if isinstance(default, int) else float)(text)
    except ValueError:
        raise UserError(f"--set {name}={text}: expected a number") from None


def _default(key: str):
    group, _, name = key.rpartition(".")
    cls = GROUPS[group] if group else Config
    f = _fields(cls)[name]
    return f.default


def replace(cfg: Config, changes: dict) -> Config:
    """``cfg`` with ``changes`` ({'key' or 'group.key': value}) applied, each group checked anew."""
    top = {k: v for k, v in changes.items() if "." not in k}
    for g in GROUPS:
        mine = {k.partition(".")[2]: v for k, v in changes.items() if k.startswith(g + ".")}
        if mine:
            top[g] = dataclasses.replace(getattr(cfg, g), **mine)
    return dataclasses.replace(cfg, **top)


def resolve_key(key: str) -> tuple:
    """The group.key names a ``--set`` key stands for (a flat name of earlier releases: its
    new names), or a UserError naming the known keys."""
    if key in FLAT:
        return FLAT[key]
    if key not in known_keys():
        raise UserError(f"--set {key}: unknown setting; known: {', '.join(known_keys())}")
    return (key,)


def with_overrides(cfg: Config, items: list[str]) -> Config:
    """Apply ``key=value`` strings (``group.key`` for a group's field) to a Config; unknown keys
    and bad values are a UserError."""
    changes, typed = {}, {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise UserError(f"--set {item}: expected key=value, e.g. --set improve.iters=500")
        for name in resolve_key(key):
            changes[name], typed[name] = _coerce(key, _default(name), value), key
    try:
        out = replace(cfg, changes)
    except UserError as err:   # named as the user wrote it
        msg = str(err)
        for name, key in typed.items():
            msg = msg.replace(f"--set {name}=", f"--set {key}=")
        raise UserError(msg) from None
    for key in dict.fromkeys(k for k in typed.values() if k in FLAT):
        print(f"note: --set {key} is deprecated; write --set {FLAT[key][0]}", file=sys.stderr)
    return out


def _checked(name: str, v, default):
    v = tuple(v) if isinstance(v, list) else v
    ok = isinstance(v, type(default)) and (isinstance(v, bool) == isinstance(default, bool)) or \
        isinstance(default, float) and isinstance(v, int) and not isinstance(v, bool)
    if not ok:
        raise UserError(f"config.json: setting '{name}' is {v!r}, not a {type(default).__name__}; the run's "
                        f"config.json is damaged: restore it, or start a new run")
    return float(v) if isinstance(default, float) else v


def from_dict(d: dict) -> Config:
    """The Config a run recorded in its config.json ('config'): grouped, or flat as earlier
    releases wrote it; keys this version does not know are ignored; a known key of the wrong
    type is a UserError (a damaged config.json). A key the run did not record takes its default,
    except those whose default changed since (gp.prior_mean: zero), so a resumed run goes on as
    it began."""
    changes = {}
    for key, v in d.items():
        if isinstance(v, dict) and key in GROUPS:
            for k, vv in v.items():
                if k in _fields(GROUPS[key]):
                    changes[f"{key}.{k}"] = _checked(f"{key}.{k}", vv, _default(f"{key}.{k}"))
        elif key in FLAT:
            for name in FLAT[key]:
                changes.setdefault(name, _checked(key, v, _default(name)))
        elif key in _fields(Config) and key not in GROUPS:
            changes[key] = _checked(key, v, _default(key))
    # a run recorded before the residual GP had a prior mean setting used eq. (7)'s zero mean
    changes.setdefault("gp.prior_mean", "zero")
    return replace(Config(), changes)


def as_dict(cfg: Config) -> dict:
    """The config as config.json holds it: the run's fields, then one object per group."""
    return dataclasses.asdict(cfg)
