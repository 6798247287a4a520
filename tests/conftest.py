import os

# Headless rendering in this process too (tests/test_fuzz.py renders in-process): MuJoCo binds its
# GL backend when it is first imported, so it is chosen before anything imports it.
os.environ.setdefault("MUJOCO_GL", "egl")

# isort: off
import pirem  # noqa: F401  (float64; OPENBLAS_NUM_THREADS=1 before NumPy loads OpenBLAS)
import jax
# isort: on

jax.config.update("jax_numpy_rank_promotion", "raise")
