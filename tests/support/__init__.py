"""What the tests share that is not part of the library: the blind suite's generator of
concealed effects lives with the benchmarks (``benchmarks/hidden.py``), and the tests that
score the diagnosis on it import it from here."""
import importlib.util
import os

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"benchmarks_{name}", os.path.join(ROOT, "benchmarks", f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


hidden = _load("hidden")
