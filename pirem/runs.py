"""Run directories: resolved config, code version, per-rollout metrics, trajectories,
policies, plots and summary.json. Files are written to a temporary name and
renamed, so a reader never sees a half-written file."""
from __future__ import annotations

import json
import os
import subprocess
import time

import numpy as np

import pirem
from pirem.errors import UserError


def code_version() -> dict:
    """Package version and, when run from a git checkout, the commit and whether it is dirty."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(pirem.__file__)))
    out = {"pirem": pirem.__version__}
    try:
        out["git_commit"] = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                                           text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        out["git_dirty"] = bool(dirty)
    except (OSError, subprocess.SubprocessError):
        out["git_commit"] = None
    return out


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    return obj


class RunDir:
    def __init__(self, path: str):
        self.path = path

    @classmethod
    def create(cls, out: str | None, plant_name: str, method: str, seed: int) -> "RunDir":
        if out is None:
            stamp = time.strftime("%Y%m%d-%H%M%S")
            out = os.path.join("runs", f"{plant_name}-{method}-seed{seed}-{stamp}")
        if os.path.exists(out) and os.listdir(out):
            raise UserError(f"{out}: run directory exists and is not empty; pass another --out")
        try:
            for sub in ("", "rollouts", "policies", "plots"):
                os.makedirs(os.path.join(out, sub), exist_ok=True)
        except OSError as err:
            raise UserError(f"{out}: cannot create run directory: {err.strerror}") from None
        return cls(out)

    def file(self, *parts) -> str:
        return os.path.join(self.path, *parts)

    def write_json(self, name: str, obj) -> None:
        tmp = self.file(name + ".tmp")
        with open(tmp, "w") as f:
            json.dump(_jsonable(obj), f, indent=2)
            f.write("\n")
        os.replace(tmp, self.file(name))

    def append_metrics(self, row: dict) -> None:
        with open(self.file("metrics.jsonl"), "a") as f:
            f.write(json.dumps(_jsonable(row)) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def write_npz(self, name: str, **arrays) -> None:
        tmp = self.file(name + ".tmp.npz")
        np.savez(tmp, **{k: np.asarray(v) for k, v in arrays.items()})
        os.replace(tmp, self.file(name))


def load_metrics(path: str) -> list[dict]:
    with open(os.path.join(path, "metrics.jsonl")) as f:
        return [json.loads(line) for line in f if line.strip()]
