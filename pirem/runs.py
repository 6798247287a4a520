"""Run directories: resolved config, code version, per-rollout metrics, trajectories,
policies, plots and summary.json. Files are written to a temporary name and
renamed, so a reader never sees a half-written file.

Every file name of a run directory is here:

=================================  ==========================================================
config.json                        plant, method, resolved config, task, code version, argv
metrics.jsonl                      one row per real rollout (its commit point: after the npz)
rollouts/rollout_NN.npz            rollout NN: t, x_true, x_meas, u, qpos, nominal, prediction,
                                   the metrics row and generator state after it (``meta``)
policies/policy_NN.npz             the policy rollout NN ran (written before it)
policies/pia_NN.npz                pi^a re-planned after rollout NN (discovery)
policies/final.npz                 the policy at the end
discovery/after_NN.json            what discovery found after rollout NN
pia_search/, pia_search_afterNN/   a derived model's PILCO in simulation (run directories)
plots/*.png                        pirem.plots
summary.json                       written last: a run without it is unfinished
=================================  ==========================================================

This module reads and writes them; :mod:`pirem.loop` builds its state from what it reads.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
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


def jsonable(obj):
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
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
            for sub in ("", "rollouts", "policies", "plots", "discovery"):
                os.makedirs(os.path.join(out, sub), exist_ok=True)
        except OSError as err:
            raise UserError(f"{out}: cannot create run directory: {err.strerror}") from None
        return cls(out)

    def file(self, *parts) -> str:
        return os.path.join(self.path, *parts)

    def write_json(self, name: str, obj) -> None:
        os.makedirs(os.path.dirname(self.file(name)), exist_ok=True)
        tmp = self.file(name + ".tmp")
        with open(tmp, "w") as f:
            json.dump(jsonable(obj), f, indent=2)
            f.write("\n")
        os.replace(tmp, self.file(name))

    def append_metrics(self, row: dict) -> None:
        with open(self.file("metrics.jsonl"), "a") as f:
            f.write(json.dumps(jsonable(row)) + "\n")
            f.flush()
            os.fsync(f.fileno())

    def write_npz(self, name: str, **arrays) -> None:
        tmp = self.file(name + ".tmp.npz")
        np.savez(tmp, **{k: np.asarray(v) for k, v in arrays.items()})
        os.replace(tmp, self.file(name))

    def rewrite_metrics(self, rows: list[dict]) -> None:
        """metrics.jsonl from the rows stored in the completed rollouts (atomically)."""
        tmp = self.file("metrics.jsonl.tmp")
        with open(tmp, "w") as f:
            for row in rows:
                f.write(json.dumps(jsonable(row)) + "\n")
        os.replace(tmp, self.file("metrics.jsonl"))


CONFIG, SUMMARY, METRICS, FINAL_POLICY = "config.json", "summary.json", "metrics.jsonl", "policies/final.npz"


def policy_name(n: int) -> str:
    return f"policies/policy_{n:02d}.npz"


def pia_name(n: int) -> str:
    return f"policies/pia_{n:02d}.npz"


def rollout_name(n: int) -> str:
    return f"rollouts/rollout_{n:02d}.npz"


def partial_name(n: int) -> str:
    """Rollout n as far as it got when a fault or Ctrl-C ended it (not a completed rollout)."""
    return f"rollouts/partial_{n:02d}.npz"


def discovery_name(n: int) -> str:
    return f"discovery/after_{n:02d}.json"


def pia_search_name(after: int | None = None) -> str:
    """A derived model's PILCO-in-simulation run directory: line 1's, or a re-plan's after rollout n."""
    return "pia_search" if after is None else f"pia_search_after{after:02d}"


def config_record(plant, config: dict, method: str, real: str = "mjcf") -> dict:
    """What config.json records of a run of ``plant`` (a :class:`pirem.plant.Plant`) on the real
    system ``real`` (``--real``) with the resolved ``config`` (:func:`pirem.config.as_dict`),
    besides the code version and argv."""
    return {"plant": plant.path, "real": real, "plant_abspath": os.path.abspath(plant.path), "cwd": os.getcwd(),
            "approx_model": plant.approx.name, "derived_marks": plant.derived_marks, "method": method,
            "config": config, "task": plant.task._asdict(), "approx_params": plant.approx_params,
            "sim_dt": plant.sim_dt, "n_substeps": plant.n_substeps, "horizon_steps": plant.horizon}


def open_run(out: str | None, resume: str | None, plant_name: str, method: str, config_json: dict):
    """A new run directory with its config.json (``config_json``, the code version added), or
    the one to resume and its completed rollouts (metrics.jsonl rewritten from them)."""
    if resume is not None:
        rundir, done = RunDir(resume), completed_rollouts(resume)
        rundir.rewrite_metrics([d["row"] for d in done])
        return rundir, done
    rundir = RunDir.create(out, plant_name, method, config_json["config"]["seed"])
    rundir.write_json(CONFIG, {**config_json, "code_version": code_version(), "argv": sys.argv})
    return rundir, []


def write_rollout(rundir: "RunDir", n: int, meta: dict, **arrays) -> None:
    """Rollout n's arrays and ``meta`` (its metrics row, ``meta["row"]``, among them), atomically:
    the commit point of rollout n; then its metrics.jsonl row."""
    rundir.write_npz(rollout_name(n), **arrays, meta=json.dumps(jsonable(meta)))
    rundir.append_metrics(meta["row"])


def plant_file(config: dict, run_dir: str) -> str:
    """The MJCF file a run was trained on, from its config.json: the path as given (relative to
    the current directory), else the absolute path recorded at training time, else the path
    relative to the directory training ran in. So a run can be rendered or resumed from anywhere
    on the machine it was trained on."""
    given = config.get("plant", "")
    candidates = [given, config.get("plant_abspath", ""),
                  os.path.join(config.get("cwd", ""), given) if given else ""]
    for c in candidates:
        if c and os.path.isfile(c):
            return c
    raise UserError(f"{run_dir}: its plant file '{given}' (config.json 'plant') is not found from {os.getcwd()}"
                    + (f" nor at {config['plant_abspath']}" if config.get("plant_abspath") else "")
                    + "; run from the directory the run was trained in, or restore the file")


DAMAGED = "damaged or not written by pirem: restore it, or start a new run"


def read_json(path: str) -> dict:
    """A run directory's JSON file as a dict; UserError (one line, naming the file) otherwise."""
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, ValueError) as err:
        raise UserError(f"{path}: not readable JSON ({type(err).__name__}); {DAMAGED}") from None
    if not isinstance(doc, dict):
        raise UserError(f"{path}: not a JSON object; {DAMAGED}")
    return doc


def read_run_config(path: str) -> dict:
    """config.json of a run directory, with the fields every reader needs, of the right types."""
    conf = read_json(path)
    for key, typ in (("plant", str), ("method", str), ("config", dict)):
        if not isinstance(conf.get(key), typ):
            raise UserError(f"{path}: field '{key}' is missing or not a {typ.__name__}; {DAMAGED}")
    return conf


def load_npz(path: str, need=()) -> dict:
    """Every array of an .npz file (read at once), with the names ``need``; UserError naming the
    file if it is unreadable or lacks one."""
    import zipfile

    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as err:
        raise UserError(f"{path}: unreadable .npz ({type(err).__name__}); {DAMAGED}") from None
    missing = [k for k in need if k not in arrays]
    if missing:
        raise UserError(f"{path}: lacks {', '.join(missing)}; {DAMAGED}")
    return arrays


ROLLOUT_ARRAYS = ("t", "x_true", "x_meas", "u", "qpos", "status")


def load_rollout(path: str) -> dict:
    """A rollouts/rollout_NN.npz file: its arrays, checked for the fields and matching lengths
    (``qpos`` has no rows for a real system that reports no simulation trace)."""
    r = load_npz(path, ROLLOUT_ARRAYS)
    n = len(r["t"]) if r["t"].ndim == 1 else -1
    if n < 2 or r["x_true"].ndim != 2 or len(r["x_true"]) != n or len(r["x_meas"]) != n or len(r["u"]) != n - 1 \
            or r["qpos"].ndim != 2 or len(r["qpos"]) == 1 or not np.all(np.isfinite(r["x_true"])):
        raise UserError(f"{path}: its arrays (t, x_true, x_meas, u, qpos) do not fit together; {DAMAGED}")
    if r["u"].ndim == 1:   # one actuator, as rollouts were written before controls were vectors
        r["u"] = r["u"][:, None]
    return r


def load_policy_file(file: str):
    """Policy parameters written by RunDir.write_npz(**params._asdict()), checked."""
    from pirem.arrays import device
    from pirem.types import PolicyParams

    z = load_npz(file, PolicyParams._fields)
    c, ell, y = z["centers"], z["log_lengthscale"], z["targets"]
    if y.ndim == 1:    # one actuator, as policies were written before controls were vectors
        z["targets"] = y = y[:, None]
    if c.ndim != 2 or ell.shape != (c.shape[1],) or y.ndim != 2 or y.shape[0] != c.shape[0] or not all(
            np.issubdtype(a.dtype, np.floating) and np.all(np.isfinite(a)) for a in (c, ell, y)):
        raise UserError(f"{file}: its policy arrays (centers, log_lengthscale, targets) do not fit together; "
                        f"{DAMAGED}")
    return PolicyParams(**{f: device(z[f]) for f in PolicyParams._fields})


def load_policy(path: str, n: int):
    """The policy parameters of rollout n (policies/policy_NN.npz)."""
    return load_policy_file(os.path.join(path, policy_name(n)))


def load_discovery(path: str, n: int) -> dict | None:
    """What discovery found after rollout n (discovery/after_NN.json), or None if it did not run."""
    f = os.path.join(path, discovery_name(n))
    if not os.path.isfile(f):
        return None
    with open(f) as fh:
        return json.load(fh)


def load_pia(path: str, n: int):
    """pi^a re-planned after rollout n (policies/pia_NN.npz)."""
    return load_policy_file(os.path.join(path, pia_name(n)))


def completed_rollouts(path: str) -> list[dict]:
    """The rollouts a (possibly killed) run completed, in order: each file is the commit point of
    one rollout, written atomically, with the metrics row and the generator state after it.
    Leftover temporary files of an interrupted write are removed."""
    from pirem.plant import Trajectory

    for sub in ("", "rollouts", "policies", "discovery"):
        d = os.path.join(path, sub)
        for f in os.listdir(d) if os.path.isdir(d) else []:
            if ".tmp" in f:
                os.remove(os.path.join(d, f))
    out = []
    n = 1
    while True:
        f = os.path.join(path, rollout_name(n))
        if not os.path.isfile(f) or not os.path.isfile(os.path.join(path, policy_name(n))):
            break
        z = load_rollout(f)
        if "meta" not in z:
            raise UserError(f"{f}: written by an older pirem without resume data; start a new run")
        try:
            meta = json.loads(str(z["meta"]))
            assert isinstance(meta, dict) and isinstance(meta["row"], dict) and "rng_state" in meta
        except (ValueError, KeyError, AssertionError):
            raise UserError(f"{f}: its resume data (meta) is unreadable; {DAMAGED}") from None
        traj = Trajectory(z["t"], z["x_true"], z["x_meas"], z["u"], z["qpos"], str(z["status"]))
        out.append({"traj": traj, **meta})
        n += 1
    return out


def load_metrics(path: str) -> list[dict]:
    with open(os.path.join(path, METRICS)) as f:
        return [json.loads(line) for line in f if line.strip()]


def die_with_parent() -> None:
    """When started by a grid (``PIREM_PARENT_PID`` set by pirem.experiments), be killed on Linux
    when that process dies (PR_SET_PDEATHSIG), and exit at once if it is gone already: a killed
    grid driver (or Ray worker) leaves no run behind still writing its cell."""
    parent = os.environ.get("PIREM_PARENT_PID")
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    ctypes.CDLL(None).prctl(1, int(signal.SIGKILL))   # PR_SET_PDEATHSIG
    if str(os.getppid()) != parent:
        sys.exit(f"error: the grid process {parent} that started this run has ended")
