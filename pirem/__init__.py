"""pirem: Policy Improvement with REsidual Model learning (PI-REM) on MuJoCo and JAX.

Importing the package switches JAX to 64-bit floats: the GP and moment-matching
path relies on Cholesky factorisations that are not reliable in float32.
"""
import jax

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"
