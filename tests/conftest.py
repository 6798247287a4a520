import pirem  # noqa: F401  (float64; OPENBLAS_NUM_THREADS=1 before NumPy loads OpenBLAS)
import jax


jax.config.update("jax_numpy_rank_promotion", "raise")
