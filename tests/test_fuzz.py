"""Hostile input across every command (issue 22): generated malformed MJCF plants, recordings,
run directories, diagnosis reports and command lines, each through the command's own ``main``
in this process. Every case must end in exit status 0 (a clean run) or 2 with ``error:`` lines
only (one per problem; several only where a plant lacks several contract items) — never a
traceback — and a refused command leaves no output behind.

The quick profile runs in the default test run; ``PIREM_FUZZ=long`` runs the full counts (more
than 500 inputs) and writes ``runs/fuzz/counts.json`` (``python benchmarks/fuzz.py`` does both).
Long work is cut where the input is not the point: ``pirem.train`` stops after a short real
rollout of the plant (a stand-in for the loop, after every check the command makes), and
``pirem.experiments`` runs no cell."""
import collections
import contextlib
import io
import json
import os
import shutil
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings, strategies as st

from pirem import plant as plants
from pirem.errors import UserError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LONG = os.environ.get("PIREM_FUZZ") == "long"
COUNTS: collections.Counter = collections.Counter()


def fuzz(n_long: int, n_quick: int):
    # no shrinking: a failing case is reported as generated (shrinking reruns whole diagnoses)
    return settings(max_examples=n_long if LONG else n_quick, deadline=None, derandomize=True,
                    phases=(Phase.explicit, Phase.reuse, Phase.generate),
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                           HealthCheck.data_too_large, HealthCheck.filter_too_much])


@pytest.fixture(scope="module", autouse=True)
def counts_file():
    yield
    if LONG:
        os.makedirs(os.path.join(ROOT, "runs", "fuzz"), exist_ok=True)
        table = collections.defaultdict(dict)
        for (cmd, outcome), n in sorted(COUNTS.items()):
            table[cmd][outcome] = n
        with open(os.path.join(ROOT, "runs", "fuzz", "counts.json"), "w") as f:
            json.dump({"total": sum(COUNTS.values()), "by_command": table}, f, indent=2)


def call(command: str, main, argv, out=None, many_lines: bool = False) -> int:
    """Run a command's main(argv) here; check the exit status, the error lines and that a refusal
    wrote nothing to ``out``. Any exception but SystemExit propagates: a failure of the test."""
    err, std = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
        try:
            code = main([str(a) for a in argv]) or 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    lines = err.getvalue().strip().splitlines()
    assert code in (0, 2), (code, err.getvalue()[-2000:])
    assert "Traceback" not in err.getvalue(), err.getvalue()[-2000:]
    if code == 2:
        errors = [ln for ln in lines if ln.startswith("error: ")]
        assert errors and (len(errors) == 1 or many_lines), lines
        assert all(len(ln) < 2000 for ln in errors)
        if out is not None:
            assert not os.path.exists(out) or (os.path.isdir(out) and not os.listdir(out)), os.listdir(out)
    COUNTS[(command, "refused" if code == 2 else "ran")] += 1
    return code


# --- MJCF plants into pirem.train -------------------------------------------------------------

with open(os.path.join(ROOT, "models", "pendulum_wall.xml"), encoding="utf-8") as _f:
    PENDULUM = _f.read()
with open(os.path.join(ROOT, "models", "cartpole_spring.xml"), encoding="utf-8") as _f:
    CARTPOLE = _f.read()
ABSURD = ["0", "-1", "-0", "1e-320", "5e-324", "1e308", "1e999", "nan", "-nan", "inf", "-inf", "", " ",
          "1 2", "abc", "0x10", "1e-12", "1e12", "3.0.1"]


def _attr_values(text: str):
    """(attribute, value) pairs of the plant whose values a fuzz case may replace."""
    import re
    return sorted(set(re.findall(r'\b(timestep|mass|damping|stiffness|ctrlrange|gear|range|armature|'
                                 r'frictionloss|springref|size|fromto|pos|data)="([^"]*)"', text)))


@st.composite
def hostile_plant(draw):
    text = draw(st.sampled_from([PENDULUM, CARTPOLE]))
    for _ in range(draw(st.integers(1, 3))):
        custom = [ln for ln in text.splitlines() if "pirem." in ln and "<" in ln]
        kind = draw(st.sampled_from(["value", "value", "drop_line", "truncate", "insert", "duplicate"]))
        if kind in ("drop_line", "duplicate") and not custom or kind == "value" and not _attr_values(text):
            kind = "insert"
        if kind == "value":
            attr, old = draw(st.sampled_from(_attr_values(text)))
            parts = old.split()
            if parts and draw(st.booleans()):   # one number of a vector, e.g. ctrlrange's upper end
                i = draw(st.integers(0, len(parts) - 1))
                parts[i] = draw(st.sampled_from(ABSURD))
                new = " ".join(parts)
            else:
                new = draw(st.sampled_from(ABSURD + [old + " " + old]))
            text = text.replace(f'{attr}="{old}"', f'{attr}="{new}"', 1)
        elif kind == "drop_line":
            text = text.replace(draw(st.sampled_from(custom)), "", 1)
        elif kind == "truncate":
            text = text[: draw(st.integers(0, len(text)))]
        elif kind == "insert":
            at = draw(st.integers(0, len(text)))
            text = text[:at] + draw(st.sampled_from(["<", ">", "\"", "&", "\x00", "\ufeff", "<joint/>", "é"])) + text[at:]
        else:
            line = draw(st.sampled_from(custom))
            text = text.replace(line, line + "\n" + line, 1)
    return text


def _short_run(plant, cfg, out, plots=True, method="pirem", **_):
    """Stands in for pirem.loop.run: one real rollout of the plant under zero control, refused
    like the loop refuses a diverging plant."""
    traj = plants.rollout(plant, lambda x: 0.0, np.random.default_rng(0), noise=True)
    if traj.status != "ok":
        raise UserError(f"{plant.path}: the real plant's {traj.status} in rollout 1; check the MJCF's "
                        f"stiffness and timestep")
    return {"solved": False, "rollouts": 1, "real_experience_s": 0.0, "simulation_time_s": 0.0,
            "learning_time_s": 0.0, "wall_time_s": 0.0, "eval_success_rate": None, "run_dir": out or "runs/x"}


@fuzz(200, 30)
@given(text=hostile_plant(), method=st.sampled_from(["pirem", "pilco", "pilco+pia"]))
def test_fuzz_train_with_hostile_plants(tmp_path_factory, text, method):
    from pirem import train

    d = tmp_path_factory.mktemp("plant")
    (d / "p.xml").write_text(text, encoding="utf-8", errors="surrogatepass")
    with mock.patch.object(train, "run", _short_run):
        call("train (plant)", train.main, [d / "p.xml", "--method", method, "--out", d / "run", "--quiet"],
             out=d / "run", many_lines=True)


# --- recordings into pirem.diagnose -----------------------------------------------------------

GOOD = "t,theta,theta_dot,u\n" + "\n".join(
    f"{0.02 * k:.2f},{0.3 * np.sin(0.1 * k):.6f},{0.03 * np.cos(0.1 * k):.6f},{0.5 * np.sin(0.37 * k):.4f}"
    for k in range(60))
cells = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["1e308", "-1e308", "1e300", "5e-324", "0", "nan", "", "abc", "1,5", "\ufeff0", '"1"']),
)


@st.composite
def hostile_recording(draw):
    lines = GOOD.splitlines()
    header, rows = lines[0].split(","), [ln.split(",") for ln in lines[1:]]
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["cell", "column", "rows", "constant", "repeat", "sep", "bom", "ragged",
                                     "extreme"]))
        if not rows or not header or len(rows[0]) < 4:   # what is left to perturb
            kind = "rows" if kind != "column" or not header else kind
        if kind == "cell":
            r, c = draw(st.integers(0, len(rows) - 1)), draw(st.integers(0, 3))
            if c < len(rows[r]):
                rows[r][c] = draw(cells)
        elif kind == "column":
            op = draw(st.sampled_from(["drop", "dup", "rename", "extra"]))
            c = draw(st.integers(0, len(header) - 1))
            if op == "drop":
                header.pop(c)
                rows = [r[:c] + r[c + 1:] for r in rows]
            elif op == "dup":
                header.append(header[c])
                rows = [r + [r[c] if c < len(r) else "0"] for r in rows]
            elif op == "rename":
                header[c] = draw(st.sampled_from(["", "Theta", "theta ", "x", "t"]))
            else:
                header.append("extra")
                rows = [r + ["1"] for r in rows]
        elif kind == "rows":
            rows = rows[: draw(st.integers(0, 30))]
        elif kind == "constant":   # every sample the same (still increasing time)
            c = draw(st.integers(1, 3))
            rows = [r[:c] + [rows[0][c]] + r[c + 1:] for r in rows]
        elif kind == "repeat":     # one sample repeated, time and all
            rows = [rows[0]] * draw(st.integers(2, 60))
        elif kind == "ragged":
            r = draw(st.integers(0, len(rows) - 1)) if rows else 0
            if rows:
                rows[r] = rows[r][: draw(st.integers(0, 3))]
        elif kind == "extreme":   # finite, but beyond what the fits can take
            c = draw(st.integers(1, 3))
            scale = draw(st.sampled_from(["1e307", "1e12", "-1e200", "1e-300"]))
            rows = [r[:c] + [f"{float(r[c]) * float(scale) if _num(r[c]) else r[c]!s}"] + r[c + 1:] for r in rows]
    sep = draw(st.sampled_from([",", ",", ";", "\t"]))
    text = sep.join(header) + "\n" + "\n".join(sep.join(r) for r in rows) + "\n"
    if draw(st.booleans()) and draw(st.booleans()):
        text = "\ufeff" + text
    return text


def _num(s) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


@pytest.mark.slow
@fuzz(150, 20)
@given(text=hostile_recording(), npz=st.booleans(), with_good=st.booleans())
def test_fuzz_diagnose_with_hostile_recordings(tmp_path_factory, text, npz, with_good):
    from pirem.diagnose import cli

    d = tmp_path_factory.mktemp("diag")
    (d / "train").mkdir()
    (d / "test").mkdir()
    (d / "test" / "b.csv").write_text(GOOD)
    if with_good:
        (d / "train" / "a0.csv").write_text(GOOD)
    if npz:   # the same table as .npz (a column per name; cells that are not numbers stay strings)
        lines = [ln.split(",") for ln in text.lstrip("\ufeff").strip().splitlines()]
        cols = {}
        for i, name in enumerate(lines[0] if lines else []):
            vals = [r[i] if i < len(r) else "" for r in lines[1:]]
            try:
                cols[name or "_"] = np.array([float(v) for v in vals])
            except ValueError:
                cols[name or "_"] = np.array(vals)
        np.savez(d / "train" / "a1.npz", **cols)
    else:
        (d / "train" / "a1.csv").write_text(text, encoding="utf-8", errors="surrogatepass")
    call("diagnose (recordings)", cli.main, ["--approx", "pendulum", "--train", d / "train", "--test", d / "test",
                                            "--out", d / "out", "--no-gp", "--no-plots"], out=d / "out")


# --- reports into pirem.train --approx-effects -------------------------------------------------

REPORT = {"approx": "pendulum", "effects": [
    {"effect": "unilateral_spring", "joint": "hinge", "coordinate": "theta",
     "params": {"stiffness": 9.0, "position": 2.8, "side": "above"}},
    {"effect": "viscous_damping", "joint": "hinge", "params": {"coefficient": 0.05}},
    {"effect": "actuator_gain", "joint": "hinge", "actuator": "", "params": {"gain": 0.9}}]}
JUNK = [None, "", "x", -1, 0, 1e308, float("nan"), float("inf"), [], {}, [1, 2], True, "above", "hinge", 1e-320]


@st.composite
def hostile_report(draw):
    rep = json.loads(json.dumps(REPORT))
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["param", "key", "effect", "joint", "top", "drop_param"]))
        if not rep.get("effects") or not isinstance(rep["effects"], list):
            break
        e = rep["effects"][draw(st.integers(0, len(rep["effects"]) - 1))]
        if not isinstance(e, dict):
            break
        if not isinstance(e.get("params"), dict):
            kind = "key" if e else "top"
        if kind == "param":
            key = draw(st.sampled_from(sorted(e["params"]) or ["x"]))
            e["params"][key] = draw(st.sampled_from(JUNK + [0.5, 2.0, 1e-3, -0.7, 1e5]))   # some still valid
        elif kind == "drop_param" and e["params"]:
            e["params"].pop(draw(st.sampled_from(sorted(e["params"]))))
        elif kind == "key" and e:
            e.pop(draw(st.sampled_from(sorted(e))))
        elif kind == "effect":
            e["effect"] = draw(st.sampled_from(["spring", "parameter", "actuator_delay", "deadzone", "backlash", "",
                                                None, 3]))
        elif kind == "joint":
            e["joint"] = draw(st.sampled_from(["slider", "", None, "hinge ", 0]))
        else:
            rep[draw(st.sampled_from(["effects", "approx"]))] = draw(st.sampled_from(JUNK + ["cartpole"]))
    raw = json.dumps(rep, allow_nan=True)
    cut = draw(st.sampled_from([None, None, None, None, None, len(raw) // 2, 0]))
    return raw if cut is None else raw[:cut]


@fuzz(100, 15)
@given(raw=hostile_report())
def test_fuzz_train_with_hostile_effect_reports(tmp_path_factory, raw):
    from pirem import train

    d = tmp_path_factory.mktemp("effects")
    (d / "report.json").write_text(raw)
    with mock.patch.object(train, "run", _short_run):
        call("train --approx-effects", train.main, [os.path.join(ROOT, "models", "pendulum_wall.xml"),
                                                    "--approx-effects", d / "report.json", "--out", d / "run",
                                                    "--quiet"], out=d / "run")


# --- run directories into pirem.render and pirem.train --resume -------------------------------

@pytest.fixture(scope="module")
def base_run(tmp_path_factory):
    from test_render import write_run

    path = tmp_path_factory.mktemp("base") / "pendulum_wall-pirem-seed0-base"
    write_run(path, n_rollouts=2)
    return path


TAMPER_FILES = ["config.json", "summary.json", "rollouts/rollout_01.npz", "rollouts/rollout_02.npz",
                "policies/policy_02.npz", "rollouts", "policies"]


@st.composite
def tampering(draw):
    ops = []
    for _ in range(draw(st.integers(1, 3))):
        target = draw(st.sampled_from(TAMPER_FILES))
        how = draw(st.sampled_from(["delete", "truncate", "garbage", "json_field", "json_drop"]))
        value = draw(st.sampled_from(JUNK + ["models/nowhere.xml", "pilco", "../../etc/passwd"]))
        ops.append((target, how, value, draw(st.integers(0, 400))))
    return ops


def _tamper(path, ops):
    for target, how, value, cut in ops:
        f = path / target
        if how == "delete":
            shutil.rmtree(f, ignore_errors=True) if f.is_dir() else f.unlink(missing_ok=True)
        elif not f.is_file():
            continue
        elif how == "truncate":
            f.write_bytes(f.read_bytes()[:cut])
        elif how == "garbage":
            f.write_bytes(b"\x00\xffnot what it should be" * (cut % 5))
        elif target.endswith(".json"):
            try:
                doc = json.loads(f.read_text())
            except ValueError:
                continue
            if not isinstance(doc, dict) or not doc:
                continue
            key = sorted(doc)[cut % len(doc)]
            if how == "json_drop":
                doc.pop(key)
            else:
                doc[key] = value
            f.write_text(json.dumps(doc, allow_nan=True))


@fuzz(80, 12)
@given(ops=tampering(), ghost=st.sampled_from(["none", "prediction", "approx"]))
def test_fuzz_render_with_tampered_run_directories(tmp_path_factory, base_run, ops, ghost):
    from pirem import render

    d = tmp_path_factory.mktemp("render") / base_run.name
    shutil.copytree(base_run, d)
    _tamper(d, ops)
    out = d.parent / "video.mp4"
    call("render (run directory)", render.main, [d, "--size", "32x24", "--fps", "2", "--ghost", ghost,
                                                "--out", out])
    if out.exists():
        assert out.stat().st_size > 0


@fuzz(60, 10)
@given(ops=tampering())
def test_fuzz_resume_with_tampered_run_directories(tmp_path_factory, base_run, ops):
    from pirem import train

    d = tmp_path_factory.mktemp("resume") / base_run.name
    shutil.copytree(base_run, d)
    (d / "summary.json").unlink()        # an unfinished run, so --resume has something to do
    _tamper(d, ops)
    with mock.patch.object(train, "run", _short_run):
        call("train --resume", train.main, ["--resume", d, "--quiet"])


# --- pirem.record -----------------------------------------------------------------------------

@fuzz(80, 12)
@given(plant=st.sampled_from(["pendulum_wall", "models/cartpole_spring.xml", "models/robots/arm2.xml", "nowhere",
                              "models/", "README.md"]),
       n=st.sampled_from(["1", "2", "0", "-3", "x", "1e3", "99999999999"]),
       seconds=st.sampled_from(["0.2", "0.5", "0", "-1", "nan", "inf", "1e308", "1e-9", "x"]),
       dt=st.sampled_from(["0.02", "0.05", "0", "-0.02", "nan", "inf", "1e-12", "7", "x"]),
       amplitude=st.sampled_from(["0.4", "1", "0", "-1", "nan", "2", "1e308"]),
       noise=st.sampled_from([None, "0", "0.01", "-1", "nan", "inf", "1e308"]),
       policy=st.sampled_from(["random", "random", "runs/nowhere", "README.md"]))
def test_fuzz_record_flags(tmp_path_factory, plant, n, seconds, dt, amplitude, noise, policy):
    from pirem import record

    d = tmp_path_factory.mktemp("record")
    argv = [plant if not plant.startswith("models/") else os.path.join(ROOT, plant), "--n", n, "--seconds", seconds,
            "--dt", dt, "--amplitude", amplitude, "--policy", policy, "--out", d / "rec"]
    if noise is not None:
        argv += ["--noise", noise]
    if call("record", record.main, argv, out=d / "rec") == 0:
        assert len(os.listdir(d / "rec")) == int(n)


# --- pirem.experiments --------------------------------------------------------------------------

@fuzz(60, 10)
@given(grid=st.sampled_from(["smoke", "paper", "ablations", "nope", ""]),
       extra=st.lists(st.sampled_from([
           ["--seeds", "0-1"], ["--seeds", "3-1"], ["--seeds", "x"], ["--seeds", "-1"], ["--seeds", ""],
           ["--methods", "pirem"], ["--methods", "pirem,nope"], ["--methods", ""],
           ["--settings", "pendulum_100"], ["--settings", "nope"], ["--set", "max_rollouts=0"],
           ["--set", "policy_iters=abc"], ["--set", "nokey=1"], ["--set", "=1"], ["--workers", "0"],
           ["--workers", "-2"], ["--also", "runs/nowhere"], ["--report-only"], ["--extend"], ["--quiet"]]),
           max_size=3))
def test_fuzz_experiments_flags(tmp_path_factory, grid, extra):
    from pirem import experiments, report

    d = tmp_path_factory.mktemp("grid")
    argv = [grid, "--out", d / "grid", *[a for pair in extra for a in pair]]
    with mock.patch.object(experiments, "run_grid", lambda *a, **k: []), \
            mock.patch.object(report, "write_all", lambda *a, **k: []):
        call("experiments", experiments.main, argv)


# --- the command lines themselves -----------------------------------------------------------------

TOKENS = ["--seed", "-1", "1e9", "x", "--out", "--max-rollouts", "0", "--set", "a=b", "policy_iters=-5",
          "--method", "nope", "--resume", "--approx", "pendulum", "--train", "--test", "--rollout", "99", "all",
          "--size", "0x0", "641x480", "axb", "--fps", "0", "nan", "--camera", "nope", "--no-plots", "--quiet",
          "--", "-", "\x00", "é", "--discover", "--no-discover", "--video", "--gif", "--ghost", "--n", "--dt"]


@fuzz(120, 18)
@given(command=st.sampled_from(["train", "diagnose", "record", "render", "experiments"]),
       tokens=st.lists(st.sampled_from(TOKENS), min_size=0, max_size=6))
def test_fuzz_command_lines(tmp_path_factory, command, tokens):
    from pirem import experiments, record, render, report, train
    from pirem.diagnose import cli

    d = tmp_path_factory.mktemp("argv")
    main = {"train": train.main, "diagnose": cli.main, "record": record.main, "render": render.main,
            "experiments": experiments.main}[command]
    first = {"train": [os.path.join(ROOT, "models", "pendulum_wall.xml")], "diagnose": [],
             "record": [os.path.join(ROOT, "models", "pendulum_wall.xml")], "render": [d / "nowhere"],
             "experiments": ["smoke"]}[command]
    with mock.patch.object(train, "run", _short_run), \
            mock.patch.object(experiments, "run_grid", lambda *a, **k: []), \
            mock.patch.object(report, "write_all", lambda *a, **k: []), \
            mock.patch.object(record, "record", lambda *a, **k: []), \
            mock.patch.object(record, "record_model", lambda *a, **k: []), \
            mock.patch.object(render, "render_in_subprocess", lambda *a, **k: 0), \
            contextlib.chdir(d):
        call(f"{command} (command line)", main, first + tokens)
