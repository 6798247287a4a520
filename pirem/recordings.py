"""Recorded trajectories: CSV (or .npz) files of ``t``, the state columns and ``u``.

A recording is one trajectory: ``t`` in s (strictly increasing), the approximate
model's state columns (``theta,theta_dot`` for the pendulum, ``p,p_dot,theta,theta_dot``
for the cart-pole; angles in rad, unwrapped, theta = 0 hanging down) and ``u``, the
control applied from that row to the next (the last row's ``u`` is not used). A
directory holds one recording per ``*.csv`` / ``*.npz`` file. Every problem is a
UserError naming the file, the row or column, and the fix.
"""
from __future__ import annotations

import csv
import glob
import os
from typing import NamedTuple

import numpy as np

from pirem.errors import UserError

MAX_ABS = 1e6   # the largest |state| or |control| a recording may hold (a 1e308 row broke the SVD)


class Recording(NamedTuple):
    name: str            # file name
    t: np.ndarray        # (T,) s
    x: np.ndarray        # (T, d) measured state
    u: np.ndarray        # (T,) control from row k to row k+1; (T, n_actuators) for several
    extra: tuple = ()    # columns the file has that the model does not use (ignored)
    missing: tuple = ()  # optional state columns the file lacks (filled with their still value)


def _read_csv(path: str):
    with open(path, "rb") as f:
        raw = f.read()
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise UserError(f"{path}: not UTF-8 text (byte {err.start}); save the recording as UTF-8 CSV") from None
    if "\x00" in text:
        raise UserError(f"{path}: contains NUL bytes; not a CSV text file")
    try:
        rows = list(csv.reader(text.splitlines()))
    except csv.Error as err:
        raise UserError(f"{path}: not readable as CSV ({err})") from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise UserError(f"{path}: empty file; a recording needs a header row (t, the state columns, u) and data")
    header = [h.strip() for h in rows[0]]
    cols = {h: [] for h in header}
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise UserError(f"{path}: row {i} has {len(row)} fields; the header has {len(header)}")
        for h, v in zip(header, row):
            try:
                cols[h].append(float(v))
            except ValueError:
                raise UserError(f"{path}: row {i}, column '{h}': '{v.strip()}' is not a number") from None
    return {h: np.array(v, dtype=np.float64) for h, v in cols.items()}, True


def _read_npz(path: str):
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as err:  # noqa: BLE001 - numpy raises many types for a damaged file
        raise UserError(f"{path}: not a readable .npz file ({type(err).__name__})") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise UserError(f"{path}: not an .npz archive of named arrays (t, the state columns, u)")
    cols = {}
    with z:
        for k in z.files:
            try:
                cols[k] = np.asarray(z[k], dtype=np.float64).reshape(-1)
            except Exception:  # noqa: BLE001 - strings, objects, a damaged member
                raise UserError(f"{path}: array '{k}' is not numeric") from None
    return cols, False


def load(path: str, state_names: tuple[str, ...], controls: tuple[str, ...] = ("u",),
         optional: dict | None = None) -> Recording:
    """One recording, validated against the approximate model's state and control columns
    (``u``, or ``u_ACTUATOR`` per actuator of a model with several). Columns the model does not
    use (a measured torque, another clock) are ignored and listed in ``extra``; ``optional``:
    groups of state columns that may be absent together, ``{(position, velocity): (value,
    value)}``, with the values they then hold (a joint that never moves: at rest, velocity 0),
    listed in ``missing``."""
    cols, is_csv = _read_csv(path) if path.endswith(".csv") else _read_npz(path)
    groups = optional or {}
    for group in groups:
        have = [c for c in group if c in cols]
        if have and len(have) < len(group):
            raise UserError(f"{path}: has {', '.join(have)} but not {', '.join(c for c in group if c not in cols)}; "
                            f"record all of {', '.join(group)} or none (a joint that never moves)")
    filled = {c: v for group, values in groups.items() if not any(c in cols for c in group)
              for c, v in zip(group, values)}
    missing = [c for c in ("t", *state_names, *controls) if c not in cols and c not in filled]
    if missing:
        extra = [c for c in cols if c not in ("t", *state_names, *controls)]
        what = f"missing {', '.join(missing)}" + (f"; extra {', '.join(extra)}" if extra else "")
        raise UserError(f"{path}: columns do not match the model ({what}); a recording for this model has "
                        f"{', '.join(('t', *state_names, *controls))}"
                        + (" (a joint's columns may all be left out where it never moves)" if groups else ""))
    absent = tuple(c for c in state_names if c in filled)
    extra = tuple(c for c in cols if c not in ("t", *state_names, *controls))
    for c in absent:
        cols[c] = np.full(len(cols["t"]), float(filled[c]))
    need = ("t", *state_names, *controls)
    n = len(cols["t"])
    if any(len(cols[c]) != n for c in need):
        raise UserError(f"{path}: columns {', '.join(need)} must all have the same length")
    if n < 3:
        raise UserError(f"{path}: {n} rows; a recording needs at least 3")
    for c in need:
        bad = np.flatnonzero(~np.isfinite(cols[c]))
        if bad.size:
            where = f"row {bad[0] + 2}" if is_csv else f"index {bad[0]}"
            raise UserError(f"{path}: {where}, column '{c}': value {cols[c][bad[0]]} is not finite (NaN or inf); "
                            f"remove or repair that sample")
    for c in need[1:]:
        bad = np.flatnonzero(np.abs(cols[c]) > MAX_ABS)
        if bad.size:
            where = f"row {bad[0] + 2}" if is_csv else f"index {bad[0]}"
            raise UserError(f"{path}: {where}, column '{c}': value {cols[c][bad[0]]:.4g} is outside +-{MAX_ABS:g}; "
                            f"states and controls are SI values of a physical system (rad, m, N), and the fits "
                            f"square and exponentiate them, so larger values are refused")
    dt = np.diff(cols["t"])
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        where = f"row {bad[0] + 3}" if is_csv else f"index {bad[0] + 1}"
        raise UserError(f"{path}: {where}: time t = {cols['t'][bad[0] + 1]} does not increase "
                        f"(previous {cols['t'][bad[0]]}); t must be strictly increasing")
    x = np.stack([cols[c] for c in state_names], axis=1)
    u = cols[controls[0]] if len(controls) == 1 else np.stack([cols[c] for c in controls], axis=1)
    return Recording(os.path.basename(path), cols["t"], x, u, extra, absent)


def load_dir(path: str, state_names: tuple[str, ...], flag: str, controls: tuple[str, ...] = ("u",),
             optional: dict | None = None) -> list[Recording]:
    """Every recording in a directory (sorted by name); ``optional``: as :func:`load`."""
    if not os.path.isdir(path):
        raise UserError(f"{flag} {path}: no such directory; pass a directory of recordings (*.csv or *.npz)")
    files = sorted(glob.glob(os.path.join(path, "*.csv")) + glob.glob(os.path.join(path, "*.npz")))
    if not files:
        raise UserError(f"{flag} {path}: no recordings (*.csv or *.npz files) in the directory")
    return [load(f, state_names, controls, optional) for f in files]


def write_csv(path: str, t: np.ndarray, x: np.ndarray, u: np.ndarray, state_names,
              controls: tuple[str, ...] = ("u",)) -> None:
    """Write one recording (atomically: a temporary name, then renamed). u: (T,) or (T, n_controls)."""
    u = np.asarray(u, float).reshape(len(t), -1)
    tmp = path + ".tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", *state_names, *controls])
        for k in range(len(t)):
            w.writerow([f"{t[k]:.6f}", *(f"{v:.9g}" for v in x[k]), *(f"{v:.9g}" for v in u[k])])
    os.replace(tmp, path)
