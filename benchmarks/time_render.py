"""Time ``python -m pirem.render``: ``python benchmarks/time_render.py [RUN_DIR] [--repeats 3]``.

Renders one 4 s rollout of RUN_DIR (default: the last) at 30 fps and 640x480,
``--repeats`` times, each a fresh CLI process, and prints the median wall time
of the whole command (Python and JAX start-up, the GL probe, the ghost's
approximate-model rollout, rendering and H.264 encoding) and of the render
call itself, as the CLI reports it. Without RUN_DIR it first trains the
pendulum (``pirem.train models/pendulum_wall.xml --seed 0``) into
``runs/bench/render-run``. Writes ``runs/bench/time_render.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("run_dir", nargs="?")
    p.add_argument("--rollout", default="last")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--size", default="640x480")
    p.add_argument("--fps", default="30")
    args = p.parse_args(argv)
    run_dir = args.run_dir
    if run_dir is None:
        run_dir = os.path.join("runs", "bench", "render-run")
        if not os.path.isfile(os.path.join(run_dir, "summary.json")):
            subprocess.run([sys.executable, "-m", "pirem.train", "models/pendulum_wall.xml", "--seed", "0",
                            "--out", run_dir, "--quiet", "--no-plots"], check=True)
    out = os.path.join("runs", "bench", "time_render.mp4")
    walls, inner = [], []
    for i in range(args.repeats):
        t = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "pirem.render", run_dir, "--rollout", args.rollout,
                            "--out", out, "--size", args.size, "--fps", args.fps],
                           capture_output=True, text=True)
        walls.append(time.perf_counter() - t)
        if r.returncode != 0:
            sys.exit(f"render failed: {r.stderr.strip()}")
        m = re.search(r"(\d+) frames.* in ([\d.]+) s \(MUJOCO_GL=(\w+)\)", r.stdout)
        inner.append(float(m.group(2)))
        print(f"repeat {i + 1}: {m.group(1)} frames, command {walls[-1]:.2f} s, render {inner[-1]:.2f} s "
              f"(MUJOCO_GL={m.group(3)})")
    res = {"run_dir": run_dir, "rollout": args.rollout, "size": args.size, "fps": float(args.fps),
           "frames": int(m.group(1)), "gl": m.group(3), "command_s": walls, "render_s": inner,
           "median_command_s": statistics.median(walls), "median_render_s": statistics.median(inner),
           "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d %H:%M:%S")}
    print(f"median over {args.repeats}: command {res['median_command_s']:.2f} s, "
          f"render {res['median_render_s']:.2f} s for {res['frames']} frames at {args.size}")
    os.makedirs(os.path.join("runs", "bench"), exist_ok=True)
    with open(os.path.join("runs", "bench", "time_render.json"), "w") as f:
        json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
