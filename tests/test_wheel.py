"""The package as a user installs it: a wheel built from the repository, installed (not
editable) into a directory of its own, and run from an empty directory with nothing of the
repository on the path. The shipped plants come with it as package data, so a plant's name
is enough for `pirem.train`, and the registered gymnasium environments load from it."""
import json
import os
import shutil
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow   # end-to-end checks (pytest -m "not slow" skips them)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """(site, env, cwd): the wheel installed with pip into ``site``; run with PYTHONPATH=site
    from the empty directory ``cwd`` (the dependencies come from this interpreter's own)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src, wheels, site, cwd = tmp / "src", tmp / "wheels", tmp / "site", tmp / "empty"
    cwd.mkdir()
    # a copy, so that the build's own build/ and egg-info never land in (or come from) the checkout
    shutil.copytree(ROOT, src, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", ".venv", "runs", "render", "build", "*.egg-info", "__pycache__", ".pytest_cache"))
    pip = [sys.executable, "-m", "pip", "-q", "--disable-pip-version-check"]
    subprocess.run(pip + ["wheel", "--no-deps", "-w", str(wheels), str(src)], check=True, cwd=cwd,
                   capture_output=True, timeout=600)
    (wheel,) = list(wheels.glob("pirem-*.whl"))
    subprocess.run(pip + ["install", "--no-deps", "--target", str(site), str(wheel)], check=True,
                   cwd=cwd, capture_output=True, timeout=600)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"} | {
        "PYTHONPATH": str(site), "PIREM_JAX_CACHE": "off"}
    return site, env, cwd


def _python(installed, code_or_args, timeout=600):
    site, env, cwd = installed
    args = ["-c", code_or_args] if isinstance(code_or_args, str) else code_or_args
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_the_wheel_carries_the_plants_and_is_the_package_imported(installed):
    site = str(installed[0])
    r = _python(installed, "import pirem, pirem.plant as p; print(pirem.__file__); "
                           "print(sorted(p.shipped()))")
    assert r.returncode == 0, r.stderr
    where, names = r.stdout.splitlines()[-2:]
    assert where.startswith(site), f"imported {where}, not the installed wheel under {site}"
    assert {"pendulum_wall", "cartpole_spring", "arm_friction"} <= set(eval(names))


def test_gymnasium_make_resets_and_steps_from_the_wheel(installed):
    r = _python(installed, "import gymnasium, pirem.envs; env = gymnasium.make('pirem/PendulumWall-v0'); "
                           "obs, _ = env.reset(seed=0); out = env.step(env.action_space.sample()); "
                           "print(obs.shape, out[0].shape, env.spec.max_episode_steps)")
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[-1] == "40"


def test_train_takes_a_shipped_plant_by_name_from_the_wheel(installed):
    r = _python(installed, ["-m", "pirem.train", "pendulum_wall", "--max-rollouts", "1", "--quiet",
                            "--no-plots", "--out", "run", "--set", "pia_iters=50", "--set",
                            "pia_attempts=1"])
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    summary = json.loads((installed[2] / "run" / "summary.json").read_text())
    assert summary["rollouts"] == 1 and summary["plant"].endswith("pendulum_wall.xml")
