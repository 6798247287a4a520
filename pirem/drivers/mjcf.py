"""``python -m pirem.drivers.mjcf PLANT.xml [--pace 1.0] [--tcp PORT]``: an MJCF plant behind
pirem's line protocol (:mod:`pirem.real.driver`), paced to wall-clock time, as a hardware
driver would be.

Each ``step`` holds u for one control period of the plant's task and answers when the period has
passed on the wall clock (``--pace 2`` runs twice as fast as real time, ``--pace 0`` as fast as
it can). ``stop`` sets every control to 0. It speaks on stdin/stdout (started by ``--real
driver:'python -m pirem.drivers.mjcf PLANT'``), or with ``--tcp PORT`` listens on 127.0.0.1:PORT
and serves one connection after another (``--real tcp:127.0.0.1:PORT``). Its states are the
simulator's own (``exact``), so pirem adds the task's measurement noise, as it does for the MJCF
route, and a run through the driver sees the same rollouts.
"""
from __future__ import annotations

import argparse
import json
import socket
import sys
import time

import numpy as np

from pirem import plant as plants
from pirem.real.driver import PROTOCOL


class Session:
    def __init__(self, plant: plants.Plant, pace: float):
        self.plant, self.pace, self.sim, self.t0, self.k = plant, pace, plants.Simulation(plant), None, 0

    def handle(self, msg: dict) -> dict | None:
        op, seq = msg.get("op"), msg.get("seq")
        if op == "hello":
            return {"ok": True, "seq": seq, "protocol": PROTOCOL, "state_names": list(self.plant.state_names),
                    "n_u": self.plant.task.n_u, "ctrl_dt": self.plant.task.ctrl_dt, "exact": True}
        if op == "reset":
            x = self.sim.reset(np.asarray(msg["x0"], dtype=np.float64))
            self.t0, self.k = time.monotonic(), 0
            return {"ok": True, "seq": seq, "x": x.tolist(), "t": 0.0}
        if op == "step":
            u = plants.controls(msg["u"], self.plant.task.u_max)   # the driver's own limits
            x, t = self.sim.step(u)
            self.k += 1
            if self.pace > 0 and self.t0 is not None:
                time.sleep(max(0.0, self.t0 + self.k * self.plant.task.ctrl_dt / self.pace - time.monotonic()))
            return {"ok": True, "seq": seq, "x": [float(v) for v in x], "t": t}
        if op == "stop":
            self.sim.stop()
            return {"ok": True, "seq": seq}
        if op == "close":
            self.sim.stop()
            return None
        return {"ok": False, "seq": seq, "error": f"unknown op {op!r}"}


def serve(plant, pace: float, lines, write) -> None:
    """Answer requests line by line until close or end of input."""
    session = Session(plant, pace)
    for line in lines:
        if not line.strip():
            continue
        try:
            reply = session.handle(json.loads(line))
        except (ValueError, KeyError, TypeError) as err:
            reply = {"ok": False, "seq": None, "error": f"{type(err).__name__}: {err}"}
        if reply is None:
            return
        write(json.dumps(reply) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m pirem.drivers.mjcf", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("plant")
    p.add_argument("--pace", type=float, default=1.0, help="simulated seconds per wall-clock second (0: unpaced)")
    p.add_argument("--tcp", type=int, default=None, metavar="PORT", help="listen on 127.0.0.1:PORT")
    args = p.parse_args(argv)
    plant = plants.load(args.plant)
    if args.tcp is None:
        def write(s):
            sys.stdout.write(s)
            sys.stdout.flush()
        serve(plant, args.pace, sys.stdin, write)
        return 0
    with socket.create_server(("127.0.0.1", args.tcp)) as server:
        print(f"pirem driver for {plant.path} on 127.0.0.1:{args.tcp}", file=sys.stderr, flush=True)
        while True:
            conn, _ = server.accept()
            with conn, conn.makefile("r") as lines:
                serve(plant, args.pace, lines, lambda s: conn.sendall(s.encode()))


if __name__ == "__main__":
    sys.exit(main())
