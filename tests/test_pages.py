"""The pages (pirem.pages): a run's index.html, a diagnosis's report.html and a grid's
index.html, each loaded in headless Chromium (Debian's package; the browser tests skip where it
is not installed): no console message, every image decoded and the video's metadata loaded
(the page's own check, ``data-check``), and the figures it shows equal to the files it was made
from. Bad input to ``python -m pirem.report`` is one line, exit 2, nothing written."""
import json
import os
import re
import shutil
import subprocess
import sys

import pytest

from pirem import report

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
FAST = ["--set", "replan.restarts=4,2,2", "--set", "replan.iters=50,50,50", "--set", "pia.iters=40",
        "--set", "pia.restarts=2", "--set", "pia.starts=2", "--set", "replan.starts=2",
        "--set", "replan.polish_starts=4", "--set", "replan.polish_iters=50", "--set", "improve.iters=20",
        "--set", "gp.steps=10", "--set", "eval.rollouts=2", "--quiet", "--seed", "0"]
ENV = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))


def browse(page: str) -> tuple[str, str]:
    """(the DOM after load, Chromium's log) of a page opened from disk."""
    r = subprocess.run([CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr",
                        "--v=0", "--virtual-time-budget=8000", "--dump-dom", "file://" + os.path.abspath(page)],
                       capture_output=True, text=True, timeout=120)
    return r.stdout, r.stderr


def fields(dom: str) -> dict:
    return {k: re.sub(r"<[^>]+>", "", v) for k, v in re.findall(r'data-field="([^"]+)">(.*?)</(?:span|b)>', dom)}


def check_in_browser(page: str) -> dict:
    dom, log = browse(page)
    head = re.search(r"<html[^>]*>", dom).group(0)
    assert 'data-check="ok"' in head, head
    assert "CONSOLE" not in log, [ln for ln in log.splitlines() if "CONSOLE" in ln]
    assert int(re.search(r'data-load-ms="(\d+)"', head).group(1)) < 5000
    return fields(dom)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A finished PI-REM run with discovery, its plots and a video of its last rollout."""
    out = tmp_path_factory.mktemp("pages") / "run"
    r = subprocess.run([sys.executable, "-m", "pirem.train", "models/pendulum_wall.xml", *FAST, "--out", str(out),
                        "--video"], capture_output=True, text=True, timeout=600, cwd=ROOT, env=ENV)
    assert r.returncode == 0, r.stderr
    return str(out)


@pytest.mark.slow
def test_a_run_page_shows_its_summary_and_loads(run_dir):
    page = os.path.join(run_dir, "index.html")
    assert os.path.isfile(page)
    text = open(page).read()
    assert "<video" in text and "After rollout 1" in text and "data:image/png;base64," in text
    s = json.load(open(os.path.join(run_dir, "summary.json")))
    rows = [json.loads(ln) for ln in open(os.path.join(run_dir, "metrics.jsonl"))]
    if CHROMIUM is None:
        pytest.skip("no chromium: the page's contents are checked above, the browser load is not")
    f = check_in_browser(page)
    assert f["rollouts"] == str(s["rollouts"]) and f["solved"] == ("solved" if s["solved"] else "NOT solved")
    assert float(f["eval_success_rate"]) == pytest.approx(s["eval_success_rate"], rel=1e-3)
    assert float(f["wall_time_s"]) == pytest.approx(s["wall_time_s"], rel=1e-2)
    for r in rows:
        assert float(f[f"rollout_{r['rollout']}_cost"]) == pytest.approx(r["real_cost"], rel=1e-3)


@pytest.mark.slow
def test_a_diagnosis_page_and_a_grid_page_load(tmp_path, run_dir):
    def cli(*args):
        r = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=600, cwd=ROOT,
                           env=ENV)
        assert r.returncode == 0, r.stderr
    for name, n, seed in (("train", 3, 0), ("test", 1, 1)):
        cli("pirem.record", "models/cartpole_spring.xml", "--n", str(n), "--seconds", "4", "--seed", str(seed),
            "--out", str(tmp_path / name))
    cli("pirem.diagnose", "--approx", "models/cartpole_spring.xml", "--train", str(tmp_path / "train"),
        "--test", str(tmp_path / "test"), "--out", str(tmp_path / "diag"), "--no-gp")
    rep = json.load(open(tmp_path / "diag" / "report.json"))
    page = tmp_path / "diag" / "report.html"
    text = page.read_text()
    assert rep["effects"] and "The MJCF change" in text and 'class="add"' in text   # the diff's + line
    grid = tmp_path / "grid"
    shutil.copytree(run_dir, grid / "cells" / "pendulum_100" / "pirem" / "seed0")
    (grid / "cells" / "pendulum_100" / "pirem" / "seed1").mkdir(parents=True)
    (grid / "cells" / "pendulum_100" / "pirem" / "seed1" / "failed.json").write_text(json.dumps({"error": "boom"}))
    shutil.copy(os.path.join(run_dir, "config.json"), grid / "cells" / "pendulum_100" / "pirem" / "seed2")
    gpage = report.main([str(grid)]) == 0 and grid / "index.html"
    assert "boom" in gpage.read_text() and "unfinished" in gpage.read_text()
    if CHROMIUM is None:
        pytest.skip("no chromium")
    f = check_in_browser(str(page))
    assert f["n_effects"] == str(len(rep["effects"])) and float(f["fit_after"]) == pytest.approx(rep["fit"]["after"],
                                                                                               rel=1e-3)
    g = check_in_browser(str(gpage))
    assert (g["n_cells"], g["n_done"], g["n_failed"], g["n_unfinished"]) == ("3", "1", "1", "1")


def test_report_on_bad_directories_is_one_line_and_writes_nothing(tmp_path):
    half = tmp_path / "half"
    half.mkdir()
    (half / "config.json").write_text(json.dumps({"plant": "x", "method": "pirem", "config": {}}))
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("hello")
    for d, want in ((tmp_path / "missing", "no such directory"), (foreign, "not a pirem run directory"),
                    (half, "unfinished")):
        r = subprocess.run([sys.executable, "-m", "pirem.report", str(d)], capture_output=True, text=True, cwd=ROOT)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and want in lines[0], r.stderr
        assert not (d / "index.html").exists()
