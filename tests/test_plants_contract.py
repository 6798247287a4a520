"""docs/plants.md's annotated example is a working plant: written to a temporary directory (from
the document itself, so the two cannot drift apart), loaded, and trained for one PI-REM iteration
through the CLI."""
import json
import os
import re
import subprocess
import sys

import pytest

from pirem import plant as plants

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def example_xml() -> str:
    with open(os.path.join(ROOT, "docs", "plants.md"), encoding="utf-8") as f:
        return re.search(r"```xml\n(.*?)```", f.read(), re.S).group(1)


def test_the_documented_example_loads_with_its_task(tmp_path):
    path = tmp_path / "my_pendulum.xml"
    path.write_text(example_xml())
    p = plants.load(str(path))
    assert p.approx.name == "pendulum" and p.task.u_max == 5.0 and p.horizon == 40
    assert p.approx_params["m"] == 1.0 and abs(p.approx_params["l"] - 1.0) < 1e-12
    assert p.approx_params["b"] == 0.01


@pytest.mark.slow
def test_the_documented_example_trains_through_the_cli(tmp_path):
    path = tmp_path / "my_pendulum.xml"
    path.write_text(example_xml())
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "pirem.train", str(path), "--max-rollouts", "2", "--out", str(out),
                        "--set", "pia_iters=40", "--set", "pia_restarts=2", "--set", "pia_starts=2", "--set", "replan_starts=2", "--set", "replan_polish_starts=4", "--set", "replan_polish_iters=50",
                        "--set", "replan_restarts=4,2,2", "--set", "replan_iters=50,50,50",
                        "--set", "policy_iters=20", "--set", "gp_steps=10", "--set", "eval_rollouts=1",
                        "--quiet", "--no-plots"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["plant"] == str(path) and 1 <= s["rollouts"] <= 2
