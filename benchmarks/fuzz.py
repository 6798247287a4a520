"""``python benchmarks/fuzz.py``: the fuzz suite's long profile (tests/test_fuzz.py with
PIREM_FUZZ=long, more than 500 generated hostile inputs across train, diagnose, record, render,
experiments and --approx-effects), then its counts per command: how many inputs each command ran
cleanly and how many it refused in one line. Writes ``runs/fuzz/counts.json``."""
from __future__ import annotations

import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def main() -> int:
    env = dict(os.environ, PIREM_FUZZ="long")
    code = subprocess.call([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                            os.path.join(ROOT, "tests", "test_fuzz.py")], cwd=ROOT, env=env)
    path = os.path.join(ROOT, "runs", "fuzz", "counts.json")
    if os.path.isfile(path):
        with open(path) as f:
            counts = json.load(f)
        print(f"{counts['total']} generated inputs ({'all passed' if code == 0 else 'FAILURES above'}):")
        for cmd, by in counts["by_command"].items():
            print(f"  {cmd:28s} " + ", ".join(f"{k} {v}" for k, v in sorted(by.items())))
    return code


if __name__ == "__main__":
    sys.exit(main())
