"""python -m pirem.render: frame count and size, motion, the pole's image angle against the
recorded angle, the ghost, and bad input. Runs headless (EGL in CI, no display)."""
import dataclasses
import json
import os
import subprocess
import sys

import imageio_ffmpeg
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pirem import plant as plants, policy
from pirem.config import Config

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def render_cli(*args, env=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "pirem.render", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT, env=env)


def read_video(path):
    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    return meta, np.stack([np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in gen])


def write_run(path, plant_file="models/pendulum_wall.xml", n_rollouts=2):
    """A finished run directory as pirem.train writes it, from real MuJoCo rollouts of an
    energy-pumping bang-bang controller (swings up into the wall) and a random RBF policy file."""
    plant = plants.load(os.path.join(ROOT, plant_file))
    rng = np.random.default_rng(0)
    (path / "rollouts").mkdir(parents=True)
    (path / "policies").mkdir()
    u_max = plant.task.u_max
    for n in range(1, n_rollouts + 1):
        gain = 0.6 + 0.4 * n / n_rollouts
        traj = plants.rollout(plant, lambda x: gain * u_max * np.sign(x[1] + 1e-3), rng)
        np.savez(path / "rollouts" / f"rollout_{n:02d}.npz", t=traj.t, x_true=traj.x_true,
                 x_meas=traj.x_meas, u=traj.u, qpos=traj.qpos, xa=np.zeros(0), ua=np.zeros(0),
                 pred_mean=np.zeros(0), pred_cov=np.zeros(0), pred_x_mean=np.zeros(0),
                 pred_x_cov=np.zeros(0), state_names=np.array(plant.state_names), status=traj.status,
                 method="pirem")
        params = policy.init_params(jax.random.PRNGKey(n), jnp.asarray(plant.task.start),
                                    jnp.array([3.0, 4.0]), 10)
        np.savez(path / "policies" / f"policy_{n:02d}.npz", **params._asdict())
    (path / "config.json").write_text(json.dumps({"plant": plant_file, "method": "pirem",
                                                  "config": dataclasses.asdict(Config())}))
    (path / "summary.json").write_text(json.dumps({"solved": False, "rollouts": n_rollouts}))
    return plant


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("render") / "pendulum_wall-pirem-seed0-test"
    write_run(path)
    return path


@pytest.mark.slow
def test_video_has_the_frames_and_size_and_moves(run_dir, tmp_path):
    out = tmp_path / "r1.mp4"
    r = render_cli(run_dir, "--rollout", "1", "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "121 frames" in r.stdout
    meta, frames = read_video(out)
    assert tuple(meta["size"]) == (640, 480)
    assert frames.shape == (121, 480, 640, 3)   # 4 s at 30 fps, both ends
    rec = np.load(run_dir / "rollouts" / "rollout_01.npz")
    t = np.arange(121) / 30.0
    speed = np.abs(np.interp(t, rec["t"], rec["x_true"][:, 1]))
    diff = np.abs(np.diff(frames.astype(np.int16), axis=0)).mean(axis=(1, 2, 3))
    moving = speed[1:] > 0.5
    assert moving.sum() > 30
    assert np.all(diff[moving] > 0.05), diff[moving].min()


def _pole_angles(frames):
    """The blue pole's image centroid as an angle about the pivot (the image centre: the
    'side' camera looks along +y at the hinge), theta = 0 hanging down, + counter-clockwise
    seen from the camera's side as in MuJoCo's hinge about +y."""
    h, w = frames.shape[1:3]
    f = frames.astype(np.int16)
    mask = (f[..., 2] > 130) & (f[..., 2] - f[..., 0] > 90) & (f[..., 1] > 80)
    out = []
    ys, xs = np.mgrid[0:h, 0:w]
    for m in mask:
        if m.sum() < 50:
            out.append(np.nan)
            continue
        dx = xs[m].mean() - w / 2
        dy_up = h / 2 - ys[m].mean()
        # tip direction in the image is (-sin theta, -cos theta)
        out.append(np.arctan2(-dx, -dy_up))
    return np.array(out)


def test_rendered_pole_rotates_with_the_recorded_angle(run_dir, tmp_path):
    out = tmp_path / "r2.mp4"
    r = render_cli(run_dir, "--rollout", "2", "--out", out, "--ghost", "none")
    assert r.returncode == 0, r.stderr[-2000:]
    _, frames = read_video(out)
    rec = np.load(run_dir / "rollouts" / "rollout_02.npz")
    sim_t = np.arange(len(rec["qpos"])) * 0.0005
    theta = np.interp(np.arange(len(frames)) / 30.0, sim_t, rec["qpos"][:, 0])
    img = _pole_angles(frames)
    ok = np.isfinite(img)
    assert ok.mean() > 0.9
    err = np.abs((img[ok] - theta[ok] + np.pi) % (2 * np.pi) - np.pi)
    assert np.ptp(theta) > 2.0             # the pole really swings
    assert np.median(err) < 0.05 and err.max() < 0.1, (np.median(err), err.max())


@pytest.mark.slow
def test_ghost_is_drawn_and_all_rollouts_follow_each_other(run_dir, tmp_path):
    out = tmp_path / "all.mp4"
    r = render_cli(run_dir, "--rollout", "all", "--out", out, "--size", "320x240", "--fps", "10")
    assert r.returncode == 0, r.stderr[-2000:]
    meta, frames = read_video(out)
    assert tuple(meta["size"]) == (320, 240) and len(frames) == 2 * 41
    plain = tmp_path / "plain.mp4"
    assert render_cli(run_dir, "--rollout", "all", "--out", plain, "--size", "320x240", "--fps", "10",
                      "--ghost", "none").returncode == 0
    _, no_ghost = read_video(plain)
    # The ghost (the approximate model under a random policy) adds pixels away from the real pole.
    assert np.abs(frames.astype(int) - no_ghost.astype(int)).mean() > 0.05


def test_gif_and_default_output_path(run_dir, tmp_path):
    r = render_cli(run_dir, "--rollout", "last", "--gif", "--size", "160x120", "--fps", "5",
                   "--ghost", "none")
    assert r.returncode == 0, r.stderr[-2000:]
    out = os.path.join(ROOT, "render", run_dir.name, "rollout_02.gif")
    try:
        with open(out, "rb") as f:
            assert f.read(6) in (b"GIF89a", b"GIF87a")
    finally:
        os.remove(out)
        os.rmdir(os.path.dirname(out))


@pytest.mark.parametrize("args,expect", [
    (["{missing}"], "no such run directory"),
    (["{unfinished}"], "unfinished"),
    (["{run}", "--rollout", "3"], "out of range: "),
    (["{run}", "--rollout", "first"], "expected a rollout number"),
    (["{run}", "--size", "640"], "expected WIDTHxHEIGHT"),
])
def test_bad_input_is_one_line_and_exit_2(run_dir, tmp_path, args, expect):
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / "config.json").write_text("{}")
    paths = {"missing": tmp_path / "nope", "unfinished": unfinished, "run": run_dir}
    r = render_cli(*[a.format(**paths) for a in args])
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0], r.stderr


def test_unusable_gl_backend_is_one_line_and_exit_2(run_dir, tmp_path):
    out = tmp_path / "x.mp4"
    r = render_cli(run_dir, "--out", out, env=dict(os.environ, MUJOCO_GL="bogus"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "MUJOCO_GL=bogus" in lines[0] and "apt-get install" in lines[0]
    assert not out.exists() and not list(tmp_path.glob("x.mp4*"))


def test_no_working_backend_names_what_was_tried(monkeypatch, capsys):
    from pirem import render
    from pirem.errors import exits_cleanly

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(render, "_probe_backend", lambda name: f"no {name} here")
    with pytest.raises(SystemExit) as exc:
        exits_cleanly(render.find_gl_backend)()
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "MUJOCO_GL=egl (no egl here)" in err
    assert "MUJOCO_GL=osmesa (no osmesa here)" in err and "libosmesa6" in err


def test_plant_file_is_found_from_any_directory(tmp_path, monkeypatch):
    """pirem.render and pirem.train --resume find the run's MJCF away from the training
    directory: by the absolute path recorded in config.json, else relative to the recorded cwd;
    otherwise one line naming the run, the field and what to do."""
    from pirem.errors import UserError
    from pirem.runs import plant_file
    monkeypatch.chdir(tmp_path)
    rel = "models/pendulum_wall.xml"
    assert plant_file({"plant": rel, "plant_abspath": os.path.join(ROOT, rel)}, "r") == os.path.join(ROOT, rel)
    assert plant_file({"plant": rel, "cwd": ROOT}, "r") == os.path.join(ROOT, rel)
    with pytest.raises(UserError) as e:
        plant_file({"plant": rel, "plant_abspath": "/nowhere/x.xml"}, "runs/r")
    msg = str(e.value)
    assert "\n" not in msg and "runs/r" in msg and "config.json 'plant'" in msg and "/nowhere/x.xml" in msg
