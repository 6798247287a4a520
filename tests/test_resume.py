"""Crash safety and determinism of pirem.train: SIGKILL at several points, --resume, and the
completed run must be exactly the uninterrupted one."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

pytestmark = pytest.mark.slow   # end-to-end checks (pytest -m "not slow" skips them)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAST = ["--set", "replan_restarts=4,2,2", "--set", "replan_iters=50,50,50", "--set", "pia_iters=40", "--set", "pia_restarts=2", "--set", "pia_starts=2", "--set", "replan_starts=2", "--set", "replan_polish_starts=4", "--set", "replan_polish_iters=50", "--set", "policy_iters=20",
        "--set", "gp_steps=10", "--set", "eval_rollouts=2", "--quiet", "--no-plots"]
PLANT = "models/pendulum_wall.xml"
ENV = dict(os.environ, PYTHONUNBUFFERED="1")


def train(*args, timeout=400):
    return subprocess.run([sys.executable, "-m", "pirem.train", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=ENV)


def kill_at(args, trigger: str, delay: float = 0.0, timeout: float = 300):
    """Start pirem.train, SIGKILL it `delay` s after a stdout line containing `trigger`."""
    proc = subprocess.Popen([sys.executable, "-m", "pirem.train", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=ENV)
    seen = []
    t0 = time.time()
    for line in proc.stdout:
        seen.append(line)
        if trigger in line:
            time.sleep(delay)
            break
        if time.time() - t0 > timeout:
            break
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    return "".join(seen)


def rollouts(run):
    out = []
    for f in sorted(os.listdir(os.path.join(run, "rollouts"))):
        with np.load(os.path.join(run, "rollouts", f)) as z:
            out.append({k: np.array(z[k]) for k in ("t", "x_true", "x_meas", "u", "qpos")})
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    r = train(PLANT, "--max-rollouts", "3", "--out", out, *FAST)
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def test_killed_runs_resume_to_the_uninterrupted_result(reference, tmp_path):
    """Kill points: right after pi^a is found (before rollout 1 is written), during the GP fit and
    policy optimisation after rollout 1, during the redone learning of a resumed run, and during
    evaluation after the last rollout; plus a torn write (a half-written temporary file and a
    policy file whose rollout never completed). Each time --resume continues the run."""
    run = tmp_path / "run"
    args = [PLANT, "--max-rollouts", "3", "--out", run, *FAST]
    log = kill_at(args, "pi^a found")
    assert "rollout 1:" not in log and not (run / "summary.json").exists()
    log = kill_at(["--resume", run, "--quiet", "--no-plots"], "rollout 1:", delay=1.0)
    assert (run / "rollouts" / "rollout_01.npz").exists() and not (run / "summary.json").exists()
    n_ref = json.loads((reference / "summary.json").read_text())["rollouts"]
    log = kill_at(["--resume", run, "--quiet", "--no-plots"], "resuming", delay=2.0)
    assert "1 real rollout(s) completed" in log
    # a torn write: the next policy written, its rollout only half
    (run / "rollouts" / "rollout_02.npz.tmp.npz").write_bytes(b"PK\x03\x04 torn")
    log = kill_at(["--resume", run, "--quiet", "--no-plots"], f"rollout {n_ref}:", delay=0.5)
    assert f"rollout {n_ref}:" in log
    assert not (run / "summary.json").exists() or json.loads((run / "summary.json").read_text())
    if not (run / "summary.json").exists():
        r = train("--resume", run, "--quiet", "--no-plots")
        assert r.returncode == 0, r.stderr[-2000:]
    a = json.loads((reference / "summary.json").read_text())
    b = json.loads((run / "summary.json").read_text())
    assert a["rollouts"] == b["rollouts"] and a["solved"] == b["solved"] and b["resumed"]
    assert a["final_real_cost"] == pytest.approx(b["final_real_cost"], abs=1e-6)
    assert a["eval_success_rate"] == b["eval_success_rate"]
    ref, got = rollouts(reference), rollouts(run)
    assert len(ref) == len(got)
    for x, y in zip(ref, got):
        for k in x:
            assert np.array_equal(x[k], y[k]), k
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["rollout"] for r in rows] == list(range(1, len(ref) + 1))
    # the wall time goes on across the kills: each row's is at least its predecessor's (rows 1 and
    # 2 were written by different processes), the summary's at least the last row's
    walls = [r["wall_s"] for r in rows]
    assert walls == sorted(walls) and b["wall_time_s"] >= walls[-1] > 0
    assert not list(run.rglob("*.tmp*"))


def test_resume_refuses_finished_and_foreign_directories(reference, tmp_path):
    r = train("--resume", reference)
    assert r.returncode == 2 and "finished" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = train("--resume", tmp_path)
    assert r.returncode == 2 and "not a run directory" in r.stderr


def test_an_unsolved_capped_run_extends_to_the_longer_run(reference, tmp_path):
    """A run that stopped unsolved at max_rollouts = 1, extended with --resume --max-rollouts 3,
    is exactly the run made with max_rollouts = 3 from the start (rollouts, cost, evaluation).
    This is also the check that the same seed gives the same run: its first rollout is a fresh
    run's, compared bit for bit with the reference's."""
    run = tmp_path / "capped"
    r = train(PLANT, "--max-rollouts", "1", "--out", run, *FAST)
    assert r.returncode == 0, r.stderr[-2000:]
    capped = json.loads((run / "summary.json").read_text())
    assert not capped["solved"] and capped["rollouts"] == 1
    r = train("--resume", run, "--max-rollouts", "1", "--quiet", "--no-plots")
    assert r.returncode == 2 and "already has 1" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = train("--resume", run, "--max-rollouts", "3", "--quiet", "--no-plots")
    assert r.returncode == 0, r.stderr[-2000:]
    a = json.loads((reference / "summary.json").read_text())
    b = json.loads((run / "summary.json").read_text())
    assert (a["rollouts"], a["solved"], a["eval_success_rate"]) == (b["rollouts"], b["solved"], b["eval_success_rate"])
    assert a["final_real_cost"] == pytest.approx(b["final_real_cost"], abs=1e-6)
    assert b["extended_from_max_rollouts"] == 1 and b["max_rollouts"] == 3
    assert b["wall_time_s"] > capped["wall_time_s"]
    assert json.loads((run / "summary.max1.json").read_text()) == capped
    conf = json.loads((run / "config.json").read_text())
    assert conf["config"]["max_rollouts"] == 3 and conf["extensions"][0]["previous_summary"] == capped
    for x, y in zip(rollouts(reference), rollouts(run), strict=True):
        for k in x:
            assert np.array_equal(x[k], y[k]), k
    if b["solved"]:
        r = train("--resume", run, "--max-rollouts", "5", "--quiet", "--no-plots")
        assert r.returncode == 2 and "solved the task" in r.stderr


def test_a_run_killed_during_the_diagnosis_or_the_replanning_resumes_to_the_same_run(reference, tmp_path):
    """Discovery is on by default for PI-REM: kill a run right after the diagnosis after rollout 1
    reports (so during the re-planning of pi^a) and once while it diagnoses (just after rollout
    1); each resumed run ends as the uninterrupted one, rollout for rollout, with the same
    discovered effects."""
    found = json.loads((reference / "discovery" / "after_01.json").read_text())
    assert found["accepted"], "the reference run must have changed its model after rollout 1"
    for trigger, delay in (("discovery after rollout 1", 0.3), ("rollout 1:", 0.2)):
        run = tmp_path / f"run-{delay}"
        log = kill_at([PLANT, "--max-rollouts", "3", "--out", run, *FAST], trigger, delay=delay)
        assert trigger in log and not (run / "summary.json").exists()
        r = train("--resume", run, "--quiet", "--no-plots")
        assert r.returncode == 0, r.stderr[-2000:]
        a = json.loads((reference / "summary.json").read_text())
        b = json.loads((run / "summary.json").read_text())
        assert (a["rollouts"], a["solved"], a["eval_success_rate"]) == (b["rollouts"], b["solved"], b["eval_success_rate"])
        assert [e["params"] for e in a["discovered_effects"]] == [e["params"] for e in b["discovered_effects"]]
        for x, y in zip(rollouts(reference), rollouts(run), strict=True):
            for k in x:
                assert np.array_equal(x[k], y[k]), k
