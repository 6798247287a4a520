"""Environment factories for --real MODULE:FACTORY (tests/test_real.py)."""
import gymnasium


def heavy_pendulum(g: float = 10.0):
    """Gymnasium's Pendulum-v1 under another gravity, made by a user's own factory."""
    return gymnasium.make("Pendulum-v1", g=g)
