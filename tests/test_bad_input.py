"""Bad input, tried systematically (hypothesis): the recording reader (CSV and NPZ) and the MJCF
task reader either accept the input or raise a one-line UserError (the MJCF reader: one line per
missing contract item, each naming the file); never another exception.
A few of the generated cases are then run through the CLIs for exit status 2 and no output."""
import io
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from pirem import plant as plants, recordings
from pirem.errors import UserError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NAMES = ("theta", "theta_dot")
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def check_load(path):
    try:
        rec = recordings.load(str(path), NAMES)
    except UserError as err:
        msg = str(err)
        assert "\n" not in msg and str(path) in msg
        return "rejected"
    assert np.all(np.isfinite(rec.x)) and np.all(np.diff(rec.t) > 0) and len(rec.t) >= 3
    return "accepted"


cells = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-10**400, max_value=10**400).map(str),
    st.text(max_size=6),
    st.sampled_from(["", " ", "nan", "inf", "-inf", "1e999", "0x10", "1,2", '"3"', "\x00", "\ufeff1"]),
)
columns = st.lists(st.sampled_from(["t", "theta", "theta_dot", "u", "extra", "", "theta "]), min_size=0, max_size=6)


@SETTINGS
@given(header=columns, rows=st.lists(st.lists(cells, min_size=0, max_size=7), max_size=8),
       sep=st.sampled_from([",", ";", "\t"]), truncate=st.integers(min_value=-1, max_value=400))
def test_csv_reader_accepts_or_rejects_in_one_line(tmp_path_factory, header, rows, sep, truncate):
    text = sep.join(header) + "\n" + "\n".join(sep.join(r) for r in rows)
    data = text.encode("utf-8", errors="surrogatepass") if truncate < 0 else \
        text.encode("utf-8", errors="surrogatepass")[:truncate]
    path = tmp_path_factory.mktemp("csv") / "r.csv"
    path.write_bytes(data)
    check_load(path)


@SETTINGS
@given(data=st.binary(max_size=300))
def test_csv_reader_survives_arbitrary_bytes(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("bin") / "r.csv"
    path.write_bytes(data)
    check_load(path)


@SETTINGS
@given(arrays=st.dictionaries(
    st.sampled_from(["t", "theta", "theta_dot", "u", "x"]),
    st.one_of(st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=6).map(np.array),
              st.lists(st.text(max_size=3), max_size=4).map(np.array),
              st.just(np.zeros((2, 3)))),
    max_size=5), cut=st.integers(min_value=-1, max_value=600))
def test_npz_reader_accepts_or_rejects_in_one_line(tmp_path_factory, arrays, cut):
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue() if cut < 0 else buf.getvalue()[:cut]
    path = tmp_path_factory.mktemp("npz") / "r.npz"
    path.write_bytes(data)
    check_load(path)


with open(os.path.join(ROOT, "models", "pendulum_wall.xml"), encoding="utf-8") as _f:
    PENDULUM = _f.read()
CUSTOM_LINES = [ln for ln in PENDULUM.splitlines() if "pirem." in ln and "<" in ln]


@st.composite
def mutated_mjcf(draw):
    text = PENDULUM
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["drop_line", "bad_data", "truncate", "bytes", "attr"]))
        if kind == "drop_line":
            text = text.replace(draw(st.sampled_from(CUSTOM_LINES)), "", 1)
        elif kind == "bad_data":
            line = draw(st.sampled_from(CUSTOM_LINES))
            value = draw(st.one_of(st.text(max_size=8), st.sampled_from(["", "nan nan", "1e999", "-1", "0", "1 2 3 4 5",
                                                                          "theta:x", "phi:0.2", "cartpole"])))
            new = line.split('data="')[0] + 'data="' + value.replace('"', "").replace("<", "") + '"/>'
            text = text.replace(line, new, 1)
        elif kind == "truncate":
            text = text[: draw(st.integers(0, len(text)))]
        elif kind == "bytes":
            at = draw(st.integers(0, len(text)))
            text = text[:at] + draw(st.text(max_size=5)) + text[at:]
        else:
            text = text.replace('ctrlrange="-5 5"', draw(st.sampled_from(['', 'ctrlrange="0 5"', 'ctrlrange="-5 4"',
                                                                        'ctrllimited="false"'])), 1)
    return text


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=mutated_mjcf(), binary=st.booleans())
def test_mjcf_task_reader_accepts_or_rejects_in_one_line(tmp_path_factory, text, binary):
    path = tmp_path_factory.mktemp("mjcf") / "p.xml"
    data = text.encode("utf-8", errors="surrogatepass")
    path.write_bytes(data[:len(data) // 2] + b"\xff\xfe" + data[len(data) // 2:] if binary else data)
    try:
        plants.load(str(path))
    except UserError as err:
        # one line per problem (several only when several contract items are simply missing),
        # each naming the file
        lines = str(err).split("\n")
        assert all(line.startswith(f"{path}: ") for line in lines), lines


@pytest.mark.parametrize("content", [b"", b"\xff\xfe\x00bad", b"t,theta,theta_dot,u\n0,1,2\n", b"t,theta\n",
                                     b"t,theta,theta_dot,u\n0,0,0,0\n0,0,0,0\n0,0,0,0\n"])
def test_bad_recordings_through_the_cli_exit_2_and_write_nothing(tmp_path, content):
    train, test = tmp_path / "train", tmp_path / "test"
    train.mkdir()
    test.mkdir()
    (train / "a.csv").write_bytes(content)
    (test / "b.csv").write_bytes(b"t,theta,theta_dot,u\n0,0,0,0\n0.1,0,0,0\n0.2,0,0,0\n")
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "pirem.diagnose", "--approx", "pendulum", "--train", train,
                        "--test", test, "--out", out], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not out.exists()
