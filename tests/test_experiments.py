"""The experiment grid: the CI smoke slice, resuming, a crash contained, Ray, bad input."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from pirem import experiments

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_exp(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "pirem.experiments", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid") / "smoke"
    r = run_exp("smoke", "--out", str(out), "--quiet")
    return out, r


@pytest.mark.slow
def test_smoke_grid_runs_every_method_and_writes_tables_and_figures(smoke):
    out, r = smoke
    assert r.returncode == 0, r.stderr[-3000:]
    assert "3 runs now (0 failed)" in r.stdout
    for m in experiments.METHODS:
        s = json.loads((out / "cells" / "pendulum_100" / m / "seed0" / "summary.json").read_text())
        assert s["method"] == m and 1 <= s["rollouts"] <= 2
    table = (out / "table1.md").read_text()
    for label in ("PI-REM", "PILCO", "PILCO+π^a"):
        assert f"| {label} | 100 |" in table
    rows = (out / "table1.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[0].startswith("method,")
    for fig in ("fig3b_rms_prediction_error.png", "fig4b_expected_return.png"):
        assert (out / fig).stat().st_size > 5000
    grid = json.loads((out / "grid.json").read_text())
    assert {c["status"] for c in grid["cells"]} == {"done"}


@pytest.mark.slow
def test_a_finished_grid_is_never_redone(smoke):
    out, _ = smoke
    before = {p: p.stat().st_mtime for p in out.glob("cells/*/*/*/summary.json")}
    r = run_exp("smoke", "--out", str(out), "--quiet", timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "0 runs now" in r.stdout and "3/3 cells finished" in r.stdout
    assert {p: p.stat().st_mtime for p in out.glob("cells/*/*/*/summary.json")} == before


@pytest.mark.slow
def test_report_only_reads_missing_cells_from_also(smoke, tmp_path):
    """--also: a report over an empty --out that names the smoke grid as a further source has
    the smoke grid's own table, and nothing is run or copied."""
    src, _ = smoke
    out = tmp_path / "merged"
    r = run_exp("smoke", "--out", str(out), "--also", str(src), "--report-only", "--quiet", timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "0 runs now" in r.stdout and f"3/3 cells finished (with {src})" in r.stdout
    assert (out / "table1.md").read_text() == (src / "table1.md").read_text()
    assert not (out / "cells").exists()


def test_a_crashing_cell_is_recorded_and_the_others_still_run(tmp_path, monkeypatch):
    """A cell whose plant file is missing exits 2; the grid records its error and goes on."""
    monkeypatch.setitem(experiments.SETTINGS, "broken",
                        experiments.Setting("broken", "models/no_such_plant.xml", 1, 0))
    cells = [experiments.Cell("broken", "pirem", 0)]
    recs = experiments.run_grid(cells, str(tmp_path), (), workers=1, progress=False)
    assert recs[0]["status"] == "failed" and recs[0]["returncode"] == 2
    assert "no such file" in recs[0]["error"]
    failed = json.loads((tmp_path / "cells" / "broken" / "pirem" / "seed0" / "failed.json").read_text())
    assert failed["error"] == recs[0]["error"]


@pytest.mark.slow
def test_grid_over_a_local_ray_instance(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    r = run_exp("smoke", "--methods", "pirem", "--seeds", "1", "--out", str(out), "--ray", "local",
                "--workers", "1", "--quiet")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "1 runs now (0 failed)" in r.stdout
    s = json.loads((out / "cells" / "pendulum_100" / "pirem" / "seed1" / "summary.json").read_text())
    assert s["seed"] == 1


@pytest.mark.parametrize("args,fragment", [
    (["tables"], "unknown grid 'tables'; valid: paper, ablations, smoke"),
    (["paper", "--methods", "pilco,ddpg"], "unknown method 'ddpg'; valid: pirem, pilco, pilco+pia"),
    (["paper", "--settings", "pendulum_300"], "unknown setting 'pendulum_300'; valid: pendulum_100"),
    (["paper", "--seeds", "a-b"], "--seeds a-b"),
    (["paper", "--set", "policy_iter=3"], "unknown setting; known:"),
    (["smoke", "--also", "runs/no_such_grid"], "--also runs/no_such_grid: not a grid directory"),
])
def test_bad_grid_input_is_one_line_and_exit_2(args, fragment, tmp_path):
    r = run_exp(*args, "--out", str(tmp_path / "x"), timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], r.stderr
    assert not (tmp_path / "x" / "cells").exists()


@pytest.mark.slow
def test_a_killed_cell_is_resumed_not_restarted(tmp_path):
    """A cell killed mid-run (config.json and a completed rollout, no summary) is continued with
    pirem.train --resume: its completed rollout file is kept as it was, and the cell finishes."""
    import signal
    import time

    cell = experiments.Cell("pendulum_100", "pirem", 0)
    out = str(tmp_path / "grid")
    overrides = experiments.GRIDS["smoke"].overrides
    cmd = experiments.cell_command(cell, out, overrides)
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    for line in proc.stdout:
        if "rollout 1:" in line:
            break
    time.sleep(0.5)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    d = tmp_path / "grid" / "cells" / "pendulum_100" / "pirem" / "seed0"
    first = (d / "rollouts" / "rollout_01.npz").stat().st_mtime
    assert not (d / "summary.json").exists()
    recs = experiments.run_grid([cell], out, overrides, workers=1, progress=False)
    assert recs[0]["status"] == "done", recs
    assert (d / "rollouts" / "rollout_01.npz").stat().st_mtime == first
    assert "resuming" in (d / "stdout.log").read_text()


def test_extend_continues_only_the_cells_that_stopped_unsolved_below_the_cap(tmp_path, monkeypatch):
    """--extend: a finished cell that stopped unsolved at fewer rollouts than the grid's
    max_rollouts is continued to it (pirem.train --resume DIR --max-rollouts N, whose equality to
    the uninterrupted run tests/test_resume.py checks); solved and full-length cells are not."""
    out = str(tmp_path)
    cases = {0: {"solved": False, "rollouts": 6}, 1: {"solved": True, "rollouts": 3},
             2: {"solved": False, "rollouts": 10}, 3: None}
    cells = [experiments.Cell("cartpole_25", "pirem", k) for k in cases]
    for cell, s in zip(cells, cases.values()):
        if s is not None:
            os.makedirs(cell.dir(out))
            with open(os.path.join(cell.dir(out), "summary.json"), "w") as f:
                json.dump(s, f)
    assert [experiments.extendable(c, out, 10) for c in cells] == [True, False, False, False]
    calls = []
    monkeypatch.setattr(experiments, "run_cell", lambda c, o, ov, cwd, ext=None: calls.append((c.seed, ext))
                        or {"cell": c._asdict(), "status": "done", "seconds": 0.0})
    experiments.run_grid(cells, out, (), workers=1, progress=False, extend_to=10)
    assert sorted(calls) == [(0, 10), (3, 10)]
    calls.clear()
    experiments.run_grid(cells, out, (), workers=1, progress=False)
    assert calls == [(3, None)]


@pytest.mark.slow
def test_model_compare_refits_the_runs_own_models(smoke):
    """benchmarks/model_compare.py refits, from a grid's recorded rollouts, the very models the
    runs used: its residual GP's long-term prediction of PI-REM's rollout 2, and its dynamics GP's
    of PILCO+pi^a's rollout 2, have the RMS errors those runs recorded (to 1e-6 relative)."""
    out, _ = smoke
    cells = out / "cells" / "pendulum_100"
    for data_method, model in (("pirem", "residual"), ("pilco+pia", "dynamics")):
        metrics = [json.loads(x) for x in (cells / data_method / "seed0" / "metrics.jsonl").read_text().splitlines()]
        assert len(metrics) == 2, "the smoke runs are expected to use both their rollouts"
        r = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "model_compare.py"), str(cells),
                            "--data-method", data_method, "--seeds", "0", "--fits", "1"],
                           capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert r.returncode == 0, r.stderr[-2000:]
        res = json.loads((cells / f"model_compare.{data_method}.json").read_text())
        (row,) = res["rows"]
        assert row["fit_on"] == 1 and row["test_rollout"] == 2 and row["n_train"] == 40
        assert row[model]["long_term_rms"] == pytest.approx(metrics[1]["rms_prediction_error"], rel=1e-6)
        for m in ("residual", "dynamics"):
            assert all(np.isfinite(row[m]["one_step_srmse"])) and row[m]["one_step_srmse_mean"] > 0


TIMES = ("wall_time_s", "simulation_time_s", "learning_time_s", "discovery_time_s", "replan_time_s", "resumed", "profile_s")


def _without_times(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in TIMES}


def _cell_pids(cell_dir) -> list[int]:
    r = subprocess.run(["pgrep", "-f", f"pirem.train.*{cell_dir}"], capture_output=True, text=True)
    return [int(p) for p in r.stdout.split()]


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["local", "ray"])
@pytest.mark.parametrize("victim", ["worker", "driver"])
def test_a_grid_survives_a_killed_worker_or_driver(smoke, tmp_path, backend, victim):
    """The smoke grid's PI-REM cell, killed once its first rollout is written: its worker (the
    pirem.train process; the driver continues it with --resume at once) or the driver itself
    (the worker dies with it; rerunning the same command continues the cell). Either way the
    cell's summary.json equals the uninterrupted grid's (times aside), and the finished rollout
    is not recomputed."""
    import signal
    import time

    if backend == "ray":
        pytest.importorskip("ray")
    args = ["smoke", "--methods", "pirem", "--out", str(tmp_path / "grid"), "--quiet", "--workers", "1",
            *(["--ray", "local"] if backend == "ray" else [])]
    driver = subprocess.Popen([sys.executable, "-m", "pirem.experiments", *args], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    d = tmp_path / "grid" / "cells" / "pendulum_100" / "pirem" / "seed0"
    first = d / "rollouts" / "rollout_01.npz"
    t0 = time.time()
    while not first.exists():
        assert driver.poll() is None and time.time() - t0 < 400, "the grid ended before its first rollout"
        time.sleep(0.2)
    written = first.stat().st_mtime
    pids = _cell_pids(d)
    assert pids, "no pirem.train process for the cell"
    if victim == "worker":
        for pid in pids:
            os.kill(pid, signal.SIGKILL)
        assert driver.wait(timeout=600) == 0
    else:
        driver.kill()
        driver.wait()
        t0 = time.time()
        while _cell_pids(d) and time.time() - t0 < 60:    # the worker dies with its driver
            time.sleep(0.5)
        assert not _cell_pids(d), "the cell's run outlived the killed driver"
        assert not (d / "summary.json").exists()
        r = run_exp(*args)
        assert r.returncode == 0, r.stderr[-3000:]
    assert "resuming" in (d / "stdout.log").read_text()
    assert first.stat().st_mtime == written
    ref, _ = smoke
    expected = json.loads((ref / "cells" / "pendulum_100" / "pirem" / "seed0" / "summary.json").read_text())
    assert _without_times(json.loads((d / "summary.json").read_text())) == _without_times(expected)
