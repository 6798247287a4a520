r"""A corrected approximate model whose effects are known only to within the diagnosis's intervals.

The diagnosis (:mod:`pirem.diagnose`) reports each accepted effect with a 95 % interval per
parameter, and from one short noisy recording those intervals are not narrow: the
cart-pole's 120 N/m tether comes out within about +-3 % (measured: fits of 116.8-122.0 N/m on
ten seeds). A pi^a planned on the point estimate alone can be fragile to that error (one
policy's simulated success: 0.77 at its fitted 119.1 N/m, 0.45 at 120, 0.27 at 120.5; see
``docs/results.md``). The re-planning search therefore runs on :class:`Uncertain`: every
simulated rollout of the search, and of the success rate that picks the restart kept, draws
its own values of the effects' linear coefficients theta from N(theta_hat, Sigma), Sigma
from the reported intervals (domain randomisation over the identified uncertainty, not over
a guessed range). Its nominal, ``step`` and ``open_loop`` are the point estimate's.

Sigma: each parameter with an interval [lo, hi] is drawn independently from
N(p_hat, ((hi - lo) / (2 * 1.96) * spread)^2), mapped to the effect's coefficients
(:func:`pirem.effects.from_params`), and Sigma is the covariance of those samples
about theta_hat. Nonlinear parameters (a one-sided spring's contact position, a dead zone's
width, a delay) stay at their fitted values; a Coulomb friction's force varies as a scale on
its coefficient.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pirem import approx, draws, effects as fx
from pirem.arrays import device
from pirem.effects import effect_forces, from_params, params as effect_params
from pirem.system import Analytic

# parameters that set an effect's shape, not its size: held at their fitted values
SHAPE_PARAMS = ("position", "side", "width", "delay_s", "name", "nominal")
COVARIANCE_SAMPLES = 4000


@dataclass(frozen=True, eq=False)      # Analytic's __eq__ and __hash__, over this class's _key
class Uncertain(Analytic):
    """``model`` (the point-estimate corrected model) and, for the search, the same physics with
    its force effects' coefficients drawn per rollout: ``base`` is the model without them,
    ``effects`` their fitted forms, ``mean`` their coefficients concatenated (theta_hat) and
    ``scale`` a square root of Sigma (theta = mean + scale @ z, z ~ N(0, I))."""

    base: approx.ApproxModel | None = None
    effects: tuple = ()
    mean: tuple = ()
    scale: tuple = ()

    def draw_coefs(self, key, n: int):
        """n draws of theta: (n, p), then each effect's fixed shape parameter (``Effect.nl``: a
        one-sided spring's position, a friction's level) as q more columns, the same in every
        draw: (n, p + q). The fitted values reach the compiled programs as inputs, not as
        constants, so one run's programs serve every other run's fit from the persistent cache
        (``docs/timings.md``)."""
        z = draws.normal(key, (n, len(self.mean)))
        coefs = np.asarray(self.mean)[None, :] + z @ np.asarray(self.scale).T
        shapes = np.array([float(e.nl) for e in self.effects if e.nl is not None], dtype=np.float64)
        return device(np.concatenate([coefs, np.broadcast_to(shapes, (n, len(shapes)))], axis=1))

    def scaled_coefs(self, theta, alpha: float):
        """Draws of :meth:`draw_coefs` with their coefficients (not their shape parameters) times
        alpha: at 0 every force effect is off (a re-plan's continuation)."""
        p = len(self.mean)
        return device(np.concatenate([alpha * np.asarray(theta)[:, :p], np.asarray(theta)[:, p:]], axis=1))

    def step(self, x, u, theta=None):
        if theta is None:
            return super().step(x, u)
        # theta: (p,) coefficients, the shape parameters the fitted ones; or (p + q,) as drawn
        with_shapes = theta.shape[-1] > len(self.mean)
        effs, i, j = [], 0, len(self.mean)
        for e in self.effects:
            k = len(e.coef)
            nl = e.nl
            if nl is not None and with_shapes:
                nl, j = theta[j], j + 1
            effs.append(e._replace(coef=theta[i:i + k], nl=nl))
            i += k
        m = self.base

        def dynamics(p, x_, u_):
            return m.forced(p, x_, u_, effect_forces(m, effs, x_, u_))

        return approx.rk4_step(dynamics, self.params, x, u, self.ctrl_dt, self.n_sub)

    def _key(self):
        return super()._key() + (self.base.force_key if self.base else None, self.effects, self.mean, self.scale)


def _interval_covariance(entry: dict, e, p_hat: dict, spread: float, rng) -> np.ndarray:
    """The covariance of the effect's coefficients implied by its reported intervals: each
    parameter drawn independently from N(p_hat, (spread * width / 3.92)^2), shape parameters
    held, mapped to coefficients by :func:`from_params` (module docstring)."""
    kind = entry["effect"]
    draws = np.tile(np.asarray(e.coef, dtype=float), (COVARIANCE_SAMPLES, 1))
    varying = {k: iv for k, iv in entry.get("interval_95", {}).items()
               if k not in SHAPE_PARAMS and k in p_hat and np.all(np.isfinite(iv))}
    if varying and spread > 0:
        for s in range(COVARIANCE_SAMPLES):
            p = dict(entry["params"])
            for k in sorted(varying):          # one order, whatever the report's
                lo, hi = varying[k]
                p[k] = float(p_hat[k] + spread * (hi - lo) / (2 * 1.96) * rng.standard_normal())
            if fx.kind(kind).nl == "level":     # its force is the feature's scale: a coefficient
                key = fx.kind(kind).magnitude[0]
                draws[s] = [p[key] / p_hat[key]] if p_hat[key] else [1.0]
            else:
                draws[s] = from_params(kind, entry["joint"], p, entry.get("actuator")).coef
    d = draws - np.asarray(e.coef, dtype=float)[None, :]
    return d.T @ d / len(d)


def drawn(kind: str, joints_only: bool = False) -> bool:
    """Whether an effect of this kind has its coefficients drawn: a force (not a constant, not a
    delay), and with ``joints_only`` (a derived model's copy) neither an actuator's nor a
    friction that holds a stuck joint (``Kind.stiction``): on the copy that is the dof's own
    friction loss, in the MjModel at its fit (:func:`pirem.approx.rigid._friction_forces`), not a
    smoothed force added to it."""
    k = fx.kind(kind)
    return k.force and not (joints_only and (k.actuator or k.stiction))


def coefficient_spread(accepted: list[dict], spread: float, seed: int = 0, joints_only: bool = False):
    """The force effects of report.json entries ``accepted`` (fitted, as :class:`Effect`), theta_hat
    and a square root of Sigma, or None when no coefficient is uncertain. Sigma is
    block-diagonal over the effects, each block the covariance the effect's 95 % intervals
    imply (:func:`_interval_covariance`). (The exact fit's own covariance would be narrower,
    and is overconfident: on the 120 N/m cart-pole its stiffness std is 0.7-1.5 N/m against
    errors of up to 3.2 N/m; the intervals, the union with a bootstrap, covered 120 N/m on all
    ten seeds.) ``joints_only``: the actuators' effects and stiction frictions left out (held at their fits:
    :func:`drawn`)."""
    rng = np.random.default_rng(seed)
    effs, mean, blocks = [], [], []
    for entry in accepted:
        kind = entry["effect"]
        if not drawn(kind, joints_only):
            continue
        e = from_params(kind, entry["joint"], entry["params"], entry.get("actuator"))
        blocks.append(_interval_covariance(entry, e, effect_params(e), spread, rng))
        effs.append(e)
        mean.extend(float(c) for c in e.coef)
    if not effs:
        return None
    n = len(mean)
    cov, i = np.zeros((n, n)), 0
    for b in blocks:
        cov[i:i + len(b), i:i + len(b)] = b
        i += len(b)
    if not np.any(np.diag(cov) > 0):
        return None
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    scale = v * np.sqrt(np.maximum(w, 0.0))[None, :]
    return tuple(effs), tuple(mean), tuple(tuple(float(a) for a in row) for row in scale)


def uncertain(sim: Analytic, base: approx.ApproxModel, accepted: list[dict], spread: float,
              joints_only: bool = False) -> Analytic:
    """``sim`` (the model corrected by ``accepted``, on top of ``base``) as an :class:`Uncertain`
    whose force effects are drawn within ``spread`` times their intervals' widths; ``sim``
    itself where nothing is uncertain (no intervals, spread 0, only constants or delays).
    ``joints_only``: only the joints' effects drawn (a derived model's copy, whose actuators'
    effects are in its arrays: :func:`pirem.replan.search_model`)."""
    found = coefficient_spread(accepted, spread, joints_only=joints_only)
    if found is None or not isinstance(sim, Analytic) or base.forced is None:
        return sim
    effs, mean, scale = found
    return Uncertain(sim.model, sim.params, sim.ctrl_dt, sim.n_sub, base, effs, mean, scale)
