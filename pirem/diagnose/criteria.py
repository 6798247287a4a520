"""The thresholds of the diagnosis (see :mod:`pirem.diagnose` for where each acts)."""

BIC_MIN = 30.0          # accept an effect only above this information-criterion gain ...
SHARE_MIN = 0.005       # ... and if it explains at least this share of the residual the effects before it left
MAX_EFFECTS = 3
GRID = 60               # grid points for the unilateral spring's position
HORIZON_S = 1.0         # held-out multi-step prediction horizon
SUBSTEP_S = 0.005       # RK4 substep of the approximate model
WINDOW = 5              # samples averaged when locating mismatch
Z2_MIN = 9.0            # mean squared noise-scaled residual that counts as mismatch
EXCITED_CHI2 = 10.0     # chi^2 improvement that counts a trajectory as exciting an effect
BOOTSTRAP = 100
PARAM_FLOORS = ("stiffness", "coefficient", "gain")


MAX_DELAY_SAMPLES = 4   # the longest control delay searched, in sample periods
DELAY_HISTORY = MAX_DELAY_SAMPLES + 1   # earlier controls the transitions carry
SMOOTH_RATIO_MAX = 1.5  # von Neumann ratio below which a residual counts as structured (noise: >= 2)
MIN_SAMPLES = 25        # per recording: the windows average 5, the spring search takes the 20 most extreme
HELDOUT_GAIN_MIN = 0.2   # effects that improve the held-out error by less, with structure left, stand in
MULTISTEP_GAIN_MIN = 0.2  # a candidate under BIC_MIN is taken if it cuts the training multi-step error by this ...
MULTISTEP_CANDIDATES = 3  # ... (and the held-out one by HELDOUT_GAIN_MIN): the last round's best this many tried
DELAY_MIN_SAMPLES = 0.05  # a delay shorter than this fraction of the sample period is not named
UNDETERMINED_NEAR = 0.1  # an effect whose magnitude's interval reaches within this share of no effect, and
                         # without which the held-out error rises by less than this share, is left out
