r"""``python -m pirem.diagnose``: where do recordings and the approximate model differ, and why.

    python -m pirem.diagnose --approx pendulum --train DIR --test DIR [--out DIR]

1. **Residuals.** For every training transition k the approximate model, started
   from the measured x_k under the recorded u_k, predicts x_{k+1}; the residual
   r_k = x_{k+1} - f^a(x_k, u_k) is what it misses. Its sensitivity
   G_k = d f^a / d Q to a constant extra generalized force Q on each joint over
   the step (by forward-mode autodiff through the RK4 step) turns a candidate
   force into a predicted residual: r_k ~ G_k Q(x_mid,k, u_k), with the force
   evaluated at the midpoint of the measured states (so the measurement noise of
   x_k and x_{k+1} does not correlate with the regressors).
2. **Mismatch.** The velocity residuals, scaled by the noise level (a robust
   estimate from the corrected model's residual), are smoothed over 5 samples;
   where their mean square exceeds 9 (3 sigma) is a mismatch window.
3. **Hypotheses.** Every effect of :mod:`pirem.effects` on every joint is fit by
   linear least squares with its sign constraints (the unilateral spring's
   position by a grid search and a bounded 1-D refinement); the score is the
   gain in the Bayesian information criterion over the current model.
   Effects are accepted greedily, best first, while the gain exceeds
   ``BIC_MIN`` and the effect explains at least ``SHARE_MIN`` of the residual;
   none is accepted when the approximate model already explains the data.
4. **Uncertainty.** A bootstrap over training trajectories refits the accepted
   set; the 2.5-97.5 % percentiles are the intervals.
5. **Held-out fit.** On the --test recordings only: open-loop multi-step
   predictions over ``HORIZON_S`` segments from each measured segment start,
   under the recorded controls; the error is the RMS over segments, steps and
   state coordinates of the error divided by the coordinate's std in the test
   data (normalized multi-step RMSE), for the approximate model (``before``),
   the corrected model (``after``), and the approximate model plus a residual
   GP fit to the same training transitions (``residual_gp``).

The modules, in the order the method uses them: ``effects`` (the vocabulary of generalized
forces, and effects on a model), ``problem`` (the model, its step, the recorded transitions),
``selection`` (least squares over hypotheses, BIC), ``refine`` (the exact fit and its
standard errors), ``uncertainty`` (bootstrap, excitation, mismatch windows), ``heldout``
(multi-step scoring), ``core`` (the whole diagnosis: a :class:`Diagnosis`), ``report`` and
``plots`` (what it writes), ``cli`` (the command). ``criteria`` holds the thresholds.
"""
from pirem.diagnose.core import Diagnosis, diagnose
from pirem.diagnose.problem import (
           Problem,
           n_substeps,
           resolve_approx,
           step_fn,
           transitions,
)
from pirem.effects import Effect, corrected_model, effect_forces
from pirem.effects_file import load_effects

__all__ = ["Diagnosis", "Effect", "Problem", "corrected_model", "diagnose", "effect_forces", "load_effects",
           "n_substeps", "resolve_approx", "step_fn", "transitions"]
