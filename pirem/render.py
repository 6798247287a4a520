"""Headless video of a run's rollouts: ``python -m pirem.render RUN_DIR``.

The video replays the *recorded* real trajectory (MuJoCo ``qpos`` at every
simulation step, linearly interpolated to the frame times), so it shows exactly
what happened; nothing is re-simulated. Over it, a translucent ghost of the same
bodies shows the approximate model's trajectory under the same policy from the
same start (``--ghost approx``, the default: where the ghost and the body part,
the approximate model is wrong — at the wall or the spring), or the learned
model's predicted mean state made before the rollout (``--ghost prediction``).
Every frame is labelled with the plant, the method, the rollout, the time, the
instantaneous cost c(x) of eq. (10) and the control input.

Frames come from MuJoCo's offscreen renderer (``mujoco.Renderer``). The OpenGL
backend is chosen before MuJoCo is imported: ``MUJOCO_GL`` if set, else the first
of EGL and OSMesa that can render (each tried in a subprocess). Videos are
written through mediapy with the ffmpeg binary of imageio-ffmpeg (H.264 MP4, or
a GIF with ``--gif``), so no system ffmpeg is needed.
"""
from __future__ import annotations

import dataclasses
import glob
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np

from pirem.errors import ArgumentParser, UserError, exits_cleanly

GL_BACKENDS = ("egl", "osmesa")
GL_INSTALL_HINT = ("install one: apt-get install libegl1 libgl1-mesa-dri (EGL) or libosmesa6 (OSMesa), "
                   "then retry, or force a backend with MUJOCO_GL=egl|osmesa|glfw")
_PROBE = ("import mujoco; m = mujoco.MjModel.from_xml_string("
          "'<mujoco><worldbody><geom size=\"0.1\"/></worldbody></mujoco>'); "
          "r = mujoco.Renderer(m, 8, 8); r.update_scene(mujoco.MjData(m)); r.render(); r.close()")
GHOSTS = ("approx", "prediction", "none")


def _probe_backend(name: str) -> str | None:
    """None if MUJOCO_GL=name renders in a fresh process, else the last line of why not."""
    env = dict(os.environ, MUJOCO_GL=name)
    if name in ("egl", "osmesa"):
        env["PYOPENGL_PLATFORM"] = name
    try:
        res = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True,
                             timeout=120)
    except subprocess.TimeoutExpired:
        return "timed out"
    if res.returncode == 0:
        return None
    lines = [ln for ln in (res.stderr or res.stdout).strip().splitlines() if ln.strip()]
    return lines[-1][:160] if lines else f"exit status {res.returncode}"


def find_gl_backend() -> str:
    """The OpenGL backend to render with: MUJOCO_GL if set (used untried; a failure is
    reported when the renderer is created), else the first of EGL and OSMesa that
    renders in a fresh process. Raises UserError naming what was tried and how to
    install a backend. Changes nothing in this process."""
    forced = os.environ.get("MUJOCO_GL", "").strip().lower()
    if forced:
        return forced
    reasons = []
    for name in GL_BACKENDS:
        why = _probe_backend(name)
        if why is None:
            return name
        reasons.append(f"MUJOCO_GL={name} ({why})")
    raise UserError(f"no working OpenGL backend for headless rendering: tried {'; '.join(reasons)}; "
                    f"{GL_INSTALL_HINT}")


def select_gl_backend() -> str:
    """:func:`find_gl_backend`, then set MUJOCO_GL for this process. Must run before
    ``mujoco`` is imported here: MuJoCo binds its GL backend at import."""
    name = find_gl_backend()
    if "mujoco" in sys.modules and not os.environ.get("MUJOCO_GL"):
        raise UserError("pirem.render: MuJoCo was imported before a GL backend was chosen; "
                        f"set MUJOCO_GL={name} in the environment")
    os.environ["MUJOCO_GL"] = name
    if name in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", name)
    return name


def render_in_subprocess(run_dir: str, backend: str, extra: list[str] = ()) -> int:
    """``python -m pirem.render RUN_DIR ...`` in a fresh process (for callers that have
    already imported MuJoCo with another backend, e.g. ``pirem.train --video``)."""
    env = dict(os.environ, MUJOCO_GL=backend)
    return subprocess.run([sys.executable, "-m", "pirem.render", run_dir, *extra], env=env).returncode


# --- the run directory --------------------------------------------------------------------

@dataclass(frozen=True)
class Run:
    path: str
    name: str
    config: dict
    summary: dict
    rollouts: list   # paths of rollouts/rollout_NN.npz, in order


def load_run(path: str) -> Run:
    """A finished run directory (config.json, summary.json, rollouts/); UserError otherwise."""
    path = path.rstrip("/") or path
    if not os.path.isdir(path):
        raise UserError(f"{path}: no such run directory; pass a directory written by pirem.train "
                        f"(runs/<plant>-<method>-seed<N>-<time>/)")
    cfg_file = os.path.join(path, "config.json")
    if not os.path.isfile(cfg_file):
        raise UserError(f"{path}: not a run directory (no config.json); pass one written by pirem.train")
    if not os.path.isfile(os.path.join(path, "summary.json")):
        raise UserError(f"{path}: the run is unfinished (no summary.json); render it once pirem.train "
                        f"has ended, or render a finished run")
    from pirem import runs  # lazily: MuJoCo binds its GL backend at import

    config = runs.read_run_config(cfg_file)
    summary = runs.read_json(os.path.join(path, "summary.json"))
    rollouts = sorted(glob.glob(os.path.join(path, "rollouts", "rollout_*.npz")))
    if not rollouts:
        raise UserError(f"{path}: the run has no rollouts/rollout_NN.npz to render")
    for f in rollouts:
        runs.load_rollout(f)
    return Run(path, os.path.basename(os.path.abspath(path)), config, summary, rollouts)


def select_rollouts(run: Run, which: str) -> list[int]:
    """1-based rollout indices for --rollout N|all|last."""
    n = len(run.rollouts)
    if which == "all":
        return list(range(1, n + 1))
    if which == "last":
        return [n]
    try:
        k = int(which)
    except ValueError:
        raise UserError(f"--rollout {which}: expected a rollout number, 'all' or 'last'") from None
    if not 1 <= k <= n:
        raise UserError(f"--rollout {k} is out of range: {run.path} has rollouts 1 to {n}")
    return [k]


def parse_size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"(\d+)[xX](\d+)", text.strip())
    if not m:
        raise UserError(f"--size {text}: expected WIDTHxHEIGHT, e.g. 640x480")
    w, h = int(m.group(1)), int(m.group(2))
    if not (16 <= w <= 4096 and 16 <= h <= 4096) or w % 2 or h % 2:
        raise UserError(f"--size {text}: width and height must be even and between 16 and 4096 (H.264)")
    return w, h


# --- what one frame shows ------------------------------------------------------------------

@dataclass
class Clip:
    """Everything needed to draw one rollout, at the frame times."""

    label: str
    times: np.ndarray        # (F,) s
    qpos: np.ndarray         # (F, nq) real, interpolated
    ghost_x: np.ndarray | None   # (F, d) ghost state, or None
    cost: np.ndarray         # (F,) c(x) of the real state
    u: np.ndarray            # (F, n_u) controls held at that time


def _interp_rows(t_src, values, t):
    values = np.asarray(values, dtype=np.float64)
    return np.stack([np.interp(t, t_src, values[:, j]) for j in range(values.shape[1])], axis=1)


def ghost_states(run: Run, plant, k: int, r, kind: str):
    """The ghost's states (N+1, d) at the control times, or None."""
    if kind == "none":
        return None
    if kind == "prediction":
        pred = r["pred_x_mean"] if "pred_x_mean" in r else np.zeros((0,))
        return np.asarray(pred) if pred.size else None
    from pirem import discovery, runs, system  # lazily: MuJoCo binds its GL backend at import
    from pirem.config import from_dict

    x0 = np.asarray(r["x_true"][0])
    method = str(r["method"]) if "method" in r else run.config.get("method", "pirem")
    pol_file = os.path.join(run.path, "policies", f"policy_{k:02d}.npz")
    # the model rollout k's policy was planned on (with the effects discovery had added by then)
    planned = discovery.planned_model(plant, run.path, k)
    cfg = from_dict(run.config.get("config", {}))
    sim = system.for_plant(planned, cfg.approx_max_substep_s, cfg.derived)
    if method == "pilco" and k == 1 or not os.path.isfile(pol_file):
        # Random controls (PILCO's first rollout): the approximate model under the same controls.
        return np.asarray(sim.open_loop(x0, np.asarray(r["u"])))
    xs, _ = sim.rollout(runs.load_policy_file(pol_file), x0, len(r["u"]), plant.task.u_max)
    return np.asarray(xs)


def make_clip(run: Run, plant, k: int, fps: float, ghost: str) -> Clip:
    import jax

    from pirem import runs
    from pirem.cost import saturating_cost

    r = runs.load_rollout(run.rollouts[k - 1])
    t_ctrl = np.asarray(r["t"])
    qpos = np.asarray(r["qpos"])
    t_sim = np.arange(len(qpos)) * plant.sim_dt
    if len(qpos) == 0:   # a system that reports states only (a driver): the MJCF posed at each one
        qpos, t_sim = plant.posed(np.asarray(r["x_true"])), t_ctrl
    t_end = min(t_ctrl[-1], t_sim[-1])
    times = np.arange(int(np.floor(t_end * fps + 1e-9)) + 1) / fps
    x_true = np.asarray(r["x_true"])
    xg = ghost_states(run, plant, k, r, ghost)
    ghost_x = None if xg is None else _interp_rows(t_ctrl[: len(xg)], xg[: len(t_ctrl)], times)
    x_frames = _interp_rows(t_ctrl, x_true, times)
    task = plant.task
    cost = np.asarray(jax.jit(jax.vmap(saturating_cost, in_axes=(0, None, None)))(
        x_frames, np.asarray(task.goal), np.asarray(task.cost_width)))
    u = np.asarray(r["u"], dtype=np.float64)
    idx = np.minimum((times / task.ctrl_dt + 1e-9).astype(int), max(len(u) - 1, 0))
    method = str(r["method"]) if "method" in r else run.config.get("method", "pirem")
    label = f"{plant.name} | {method} | rollout {k} of {len(run.rollouts)}"
    return Clip(label, times, _interp_rows(t_sim, qpos, times), ghost_x, cost,
                u[idx] if len(u) else np.zeros((len(times), plant.task.n_u)))


# --- drawing --------------------------------------------------------------------------------

def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:   # Pillow < 10.1
        return ImageFont.load_default()


class FrameRenderer:
    """MuJoCo's offscreen renderer for one plant, plus the ghost and the text overlay."""

    GHOST_ALPHA = 0.35

    def __init__(self, plant, width: int, height: int, camera: str | None, shadows: bool = False):
        import mujoco

        self.mujoco = mujoco
        self.plant = plant
        model = plant.model.__copy__()
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
        self.model = model
        self.data = mujoco.MjData(model)
        self.ghost = mujoco.MjData(model)
        try:
            self.renderer = mujoco.Renderer(model, height=height, width=width)
        except Exception as err:  # noqa: BLE001 - GL failures come as several types
            raise UserError(f"MuJoCo's offscreen renderer failed with MUJOCO_GL="
                            f"{os.environ.get('MUJOCO_GL', '')}: {str(err).splitlines()[0]}; "
                            f"{GL_INSTALL_HINT}") from None
        if camera is None:
            camera = "side" if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "side") >= 0 else -1
        elif mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)]
            raise UserError(f"{plant.path}: no camera named '{camera}'; cameras: {', '.join(names) or 'none'}")
        self.camera = camera
        # Shadows and reflections cost 3-4x the frame time on a software renderer (llvmpipe).
        flags = self.renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(shadows)
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(shadows)
        self.opt = mujoco.MjvOption()
        self.pert = mujoco.MjvPerturb()
        self.width, self.height = width, height
        self.font = _font(max(12, height // 30))
        from pirem.actuators import control_label

        self.u_label = control_label(model)

    def close(self):
        self.renderer.close()

    def frame(self, clip: Clip, i: int) -> np.ndarray:
        mj = self.mujoco
        self.data.qpos[:] = clip.qpos[i]
        mj.mj_fwdPosition(self.model, self.data)   # kinematics and tendon paths
        self.renderer.update_scene(self.data, camera=self.camera)
        if clip.ghost_x is not None:
            scn = self.renderer.scene
            n0 = scn.ngeom
            self.ghost.qpos[:] = self.model.qpos0
            self.plant.set_state(self.ghost, clip.ghost_x[i])
            mj.mj_fwdPosition(self.model, self.ghost)
            mj.mjv_addGeoms(self.model, self.ghost, self.opt, self.pert,
                            int(mj.mjtCatBit.mjCAT_DYNAMIC), scn)
            for g in range(n0, scn.ngeom):
                rgba = scn.geoms[g].rgba
                scn.geoms[g].rgba[:] = [0.5 + 0.5 * rgba[0], 0.5 + 0.5 * rgba[1], 0.5 + 0.5 * rgba[2],
                                        self.GHOST_ALPHA]
        img = self.renderer.render()
        return self.overlay(img, clip, i)

    def _text_mask(self, lines):
        """White text on black as a (h, w) uint8 mask, and the height it takes."""
        from PIL import Image, ImageDraw

        step = int(getattr(self.font, "size", 11) * 1.25)
        h = step * len(lines) + 2
        im = Image.new("L", (self.width, h))
        draw = ImageDraw.Draw(im)
        for j, line in enumerate(lines):
            draw.text((0, j * step), line, fill=255, font=self.font)
        return np.asarray(im), h

    def overlay(self, img: np.ndarray, clip: Clip, i: int) -> np.ndarray:
        """The labels (top left, on a darkened band) and each control as a bar (centre = 0, ends = +-u_max)."""
        pad = max(4, self.height // 80)
        static = [clip.label] + (["translucent: approximate model's trajectory"]
                                 if clip.ghost_x is not None else [])
        key = (tuple(static),)
        if getattr(self, "_static_key", None) != key:
            self._static_key, (self._static, _) = key, self._text_mask(static)
        dynamic, _ = self._text_mask([f"t = {clip.times[i]:5.2f} s   cost c(x) = {clip.cost[i]:.3f}   "
                                      + self.u_label(clip.u[i])])
        mask = np.concatenate([self._static, dynamic])[: self.height - 2 * pad, : self.width - 2 * pad]
        img = img.copy()
        band = img[pad: pad + mask.shape[0], pad: pad + mask.shape[1]]
        rows = np.flatnonzero(mask.max(axis=1))
        cols = np.flatnonzero(mask.max(axis=0))
        if rows.size:
            r0, r1, c1 = rows[0], rows[-1] + 1, cols[-1] + 1
            band[r0:r1, :c1] = band[r0:r1, :c1] // 2
        a = mask[..., None].astype(np.uint16)
        band[:] = ((255 * a + band.astype(np.uint16) * (255 - a)) // 255).astype(np.uint8)
        y0 = pad + mask.shape[0] + pad
        bw, bh = self.width // 4, max(6, self.height // 60)
        for u, u_max in zip(np.ravel(clip.u[i]), self.plant.task.u_max):    # one bar per actuator
            if y0 + bh >= self.height:
                break
            x0, mid = pad, pad + bw // 2
            img[y0: y0 + bh, x0: x0 + bw] = (60, 60, 60)
            end = mid + int(round(np.clip(u / u_max, -1, 1) * bw / 2))
            img[y0: y0 + bh, min(mid, end): max(mid, end) + 1] = (240, 180, 40)
            img[y0: y0 + bh, mid] = (255, 255, 255)
            y0 += bh + max(2, bh // 2)
        return img


# --- writing ---------------------------------------------------------------------------------

def default_out(run: Run, which: str, gif: bool) -> str:
    name = which if which == "all" else f"rollout_{int(which):02d}"
    return os.path.join("render", run.name, name + (".gif" if gif else ".mp4"))


def render(run_dir: str, rollout: str = "last", out: str | None = None, fps: float = 30.0,
           size: tuple[int, int] = (640, 480), gif: bool = False, ghost: str = "approx",
           camera: str | None = None, shadows: bool = False) -> dict:
    """Render rollouts of a finished run to one video file; returns what was written.

    Call :func:`select_gl_backend` first in a process that has not imported MuJoCo.
    """
    import imageio_ffmpeg
    import mediapy

    from pirem import plant as plants, runs

    if ghost not in GHOSTS:
        raise UserError(f"--ghost {ghost}: expected one of {', '.join(GHOSTS)}")
    if not fps > 0:
        raise UserError(f"--fps {fps}: must be positive")
    run = load_run(run_dir)
    ks = select_rollouts(run, rollout)
    plant = plants.load(runs.plant_file(run.config, run.path))
    if plant.model is None and plant.drawing is None:
        raise UserError(f"{run_dir}: its system ({run.config.get('real', '?')}, task file {plant.path}) has no MJCF "
                        f"to draw it with; add draw = \"FILE.xml\" to the task file (docs/real.md)")
    plant = plant if plant.model is not None else dataclasses.replace(plant, model=plant.drawing)
    which = "all" if len(ks) > 1 else str(ks[0])
    out = out or default_out(run, which, gif)
    if os.path.isdir(out):
        raise UserError(f"--out {out}: is a directory; pass a file name such as {out.rstrip('/')}/video.mp4")
    t0 = time.perf_counter()
    clips = [make_clip(run, plant, k, fps, ghost) for k in ks]
    t_clips = time.perf_counter() - t0
    mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())
    fr = FrameRenderer(plant, size[0], size[1], camera, shadows)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    tmp = out + ".part" + os.path.splitext(out)[1]
    n_frames = 0
    try:
        with mediapy.VideoWriter(tmp, shape=(size[1], size[0]), fps=fps,
                                 codec="gif" if gif else "h264") as writer:
            for clip in clips:
                for i in range(len(clip.times)):
                    writer.add_image(fr.frame(clip, i))
                    n_frames += 1
        os.replace(tmp, out)
    finally:
        fr.close()
        if os.path.exists(tmp):
            os.remove(tmp)
    seconds = time.perf_counter() - t0
    return {"out": out, "frames": n_frames, "rollouts": ks, "size": list(size), "fps": fps,
            "seconds": seconds, "prepare_s": t_clips, "gl": os.environ.get("MUJOCO_GL", "")}


def parse_args(argv):
    p = ArgumentParser(prog="python -m pirem.render", description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", help="a finished run directory written by pirem.train")
    p.add_argument("--rollout", default="last", help="rollout number (1 = pi^a's), 'all' or 'last' (default)")
    p.add_argument("--out", help="output file (default render/<run-name>/rollout_NN.mp4 or all.mp4)")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--size", default="640x480", help="WIDTHxHEIGHT, even numbers (default 640x480)")
    p.add_argument("--gif", action="store_true", help="write a GIF instead of an H.264 MP4")
    p.add_argument("--ghost", default="approx", choices=GHOSTS,
                   help="translucent ghost: the approximate model's trajectory under the same policy "
                        "(approx, default), the learned model's prediction (prediction), or none")
    p.add_argument("--shadows", action="store_true",
                   help="shadows and floor reflections (3-4x slower on a software renderer)")
    p.add_argument("--camera", help="MJCF camera name (default 'side' when the model has one)")
    return p.parse_args(argv)


@exits_cleanly
def main(argv=None):
    args = parse_args(argv)
    size = parse_size(args.size)
    load_run(args.run_dir)          # cheap checks before the GL probe
    backend = select_gl_backend()
    try:
        import mujoco  # noqa: F401  (binds the GL backend chosen above)
    except Exception as err:  # noqa: BLE001 - MuJoCo raises RuntimeError/ImportError for a bad backend
        raise UserError(f"MuJoCo cannot use MUJOCO_GL={backend}: {str(err).splitlines()[-1]}; "
                        f"{GL_INSTALL_HINT}") from None
    info = render(args.run_dir, args.rollout, args.out, args.fps, size, args.gif, args.ghost, args.camera,
                  args.shadows)
    from pirem.pages import run as run_page

    run_page.refresh(args.run_dir)   # the run's page shows the new video
    print(f"wrote {info['out']}: {info['frames']} frames, {size[0]}x{size[1]} at {args.fps:g} fps, "
          f"rollout{'s' if len(info['rollouts']) > 1 else ''} {', '.join(map(str, info['rollouts']))}, "
          f"in {info['seconds']:.1f} s (MUJOCO_GL={backend})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
