"""A driver process as the real system: the line protocol a hardware driver speaks.

Each message is one line of JSON; pirem sends a request with a sequence number ``seq`` and the
driver answers it with ``{"ok": true, "seq": seq, ...}`` (or ``{"ok": false, "seq": seq,
"error": "why"}``):

=======================================  =================================================
request                                  reply
=======================================  =================================================
``{"op": "hello", "protocol": 1}``       ``"protocol": 1, "state_names": [...], "n_u": k,
                                         "ctrl_dt": s, "exact": bool`` (exact: a simulator's
                                         states, to which pirem adds the task's noise)
``{"op": "reset", "x0": [...]}``         ``"x": [...], "t": 0.0``: the state reached
``{"op": "step", "u": [...]}``           ``"x": [...], "t": s``: u held for one control
                                         period, the state after it and the time since reset
``{"op": "stop"}``                       zero command; the system left safe
``{"op": "close"}``                      the session ends (a stdin driver exits)
=======================================  =================================================

A reply that does not come within the timeout (``reply_timeout_s``: 1 s plus five control
periods; the hello 60 s), or answers another request (a stale ``seq``), or breaks this shape is
a :class:`pirem.episode.Fault`: the rollout ends with a stop. A driver that exits is one line
naming its status and its last line on stderr. A started driver runs in its own session, so a
Ctrl-C in the terminal reaches pirem alone, which then sends ``stop``; when pirem exits or is
killed, the driver's stdin closes. ``driver:COMMAND`` starts the process and speaks
on its stdin/stdout; ``tcp:HOST:PORT`` connects to a driver already listening (``python -m
pirem.drivers.mjcf PLANT --tcp PORT``).
"""
from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import tempfile
import time

import numpy as np

from pirem.episode import Fault
from pirem.errors import UserError

PROTOCOL = 1
HELLO_TIMEOUT_S = 60.0


class Channel:
    """Lines of JSON over a pair of file descriptors (a pipe pair or a socket)."""

    def __init__(self, read_fd: int, write, close):
        self.read_fd, self.write, self.close_fn, self.buf = read_fd, write, close, b""

    def send(self, obj: dict) -> None:
        try:
            self.write((json.dumps(obj) + "\n").encode())
        except (BrokenPipeError, ConnectionError, OSError) as err:
            raise Fault(f"cannot write to the driver ({type(err).__name__})") from None

    def recv(self, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self.buf:
            left = deadline - time.monotonic()
            ready = select.select([self.read_fd], [], [], max(left, 0.0))[0] if left > 0 else []
            if not ready:
                raise Fault(f"no reply within {timeout_s:g} s")
            chunk = os.read(self.read_fd, 65536)
            if not chunk:
                raise Fault("the driver closed the connection")
            self.buf += chunk
        line, self.buf = self.buf.split(b"\n", 1)
        try:
            msg = json.loads(line)
        except ValueError:
            raise Fault(f"the driver sent a line that is not JSON: {line[:80]!r}") from None
        if not isinstance(msg, dict):
            raise Fault(f"the driver sent {type(msg).__name__}, not a JSON object")
        return msg


class Driver:
    """The client side of the protocol (:class:`pirem.episode.System`)."""

    def __init__(self, channel: Channel, plant, spec: str, proc=None, stderr_file=None):
        self.channel, self.plant, self.spec, self.proc, self.stderr_file = channel, plant, spec, proc, stderr_file
        self.seq, self.exact = 0, True
        self.timeout_s = 1.0 + 5 * plant.task.ctrl_dt

    @classmethod
    def start(cls, argv: list[str], plant, spec: str) -> "Driver":
        err = tempfile.TemporaryFile()
        try:
            proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=err, bufsize=0,
                                    start_new_session=True)   # Ctrl-C reaches pirem, which stops it
        except OSError as e:
            raise UserError(f"--real {spec}: cannot start the driver ({e.strerror}: {argv[0]})") from None

        def write(data):
            proc.stdin.write(data)
            proc.stdin.flush()

        def close():
            for f in (proc.stdin, proc.stdout):
                f.close()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
        return cls(Channel(proc.stdout.fileno(), write, close), plant, spec, proc, err).hello()

    @classmethod
    def connect(cls, where: str, plant, spec: str) -> "Driver":
        host, _, port = where.rpartition(":")
        try:
            sock = socket.create_connection((host or "127.0.0.1", int(port)), timeout=10)
        except (ValueError, OSError) as e:
            raise UserError(f"--real {spec}: cannot connect to a driver at {where} ({e}); start one, e.g. "
                            f"python -m pirem.drivers.mjcf PLANT --tcp {port or 5555}") from None
        sock.setblocking(True)
        return cls(Channel(sock.fileno(), sock.sendall, sock.close), plant, spec).hello()

    def why_dead(self) -> str:
        """The driver process's exit status and last stderr line, or ''."""
        if self.proc is None or self.proc.poll() is None:
            return ""
        self.stderr_file.seek(0)
        lines = [ln for ln in self.stderr_file.read().decode(errors="replace").splitlines() if ln.strip()]
        return f"the driver exited with status {self.proc.returncode}" + (f" ({lines[-1].strip()})" if lines else "")

    def request(self, op: str, timeout_s: float | None = None, **fields) -> dict:
        self.seq += 1
        try:
            self.channel.send({"op": op, "seq": self.seq, **fields})
            while True:
                reply = self.channel.recv(self.timeout_s if timeout_s is None else timeout_s)
                if reply.get("seq") == self.seq:
                    break
                if not isinstance(reply.get("seq"), int) or reply["seq"] > self.seq:
                    raise Fault(f"the driver answered '{op}' with seq {reply.get('seq')!r}, not {self.seq}")
        except Fault as err:
            time.sleep(0.05)
            raise Fault(self.why_dead() or str(err)) from None
        if reply.get("ok") is not True:
            raise Fault(f"the driver refused '{op}': {reply.get('error', 'no reason given')}")
        return reply

    def hello(self) -> "Driver":
        try:
            r = self.request("hello", HELLO_TIMEOUT_S, protocol=PROTOCOL)
        except Fault as err:
            self.close()
            raise UserError(f"--real {self.spec}: no handshake: {err}") from None
        names, task = tuple(self.plant.state_names), self.plant.task
        problems = []
        if r.get("protocol") != PROTOCOL:
            problems.append(f"protocol {r.get('protocol')!r}, not {PROTOCOL}")
        if tuple(r.get("state_names") or ()) != names:
            problems.append(f"state {r.get('state_names')!r}, not {list(names)}")
        if r.get("n_u") != task.n_u:
            problems.append(f"{r.get('n_u')!r} controls, not {task.n_u}")
        if not isinstance(r.get("ctrl_dt"), (int, float)) or abs(r["ctrl_dt"] - task.ctrl_dt) > 1e-9:
            problems.append(f"control period {r.get('ctrl_dt')!r} s, not {task.ctrl_dt}")
        if problems:
            self.close()
            raise UserError(f"--real {self.spec}: the driver does not fit the task {self.plant.path}: "
                            + "; ".join(problems))
        self.exact = bool(r.get("exact", False))
        return self

    def state(self, reply: dict, op: str) -> tuple[np.ndarray, float]:
        x, t = reply.get("x"), reply.get("t")
        try:
            x = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            raise Fault(f"the driver's '{op}' reply has no numeric state x") from None
        if x.shape != (len(self.plant.state_names),) or not isinstance(t, (int, float)):
            raise Fault(f"the driver's '{op}' reply has x of shape {x.shape} and t {t!r}; the task's state "
                        f"has {len(self.plant.state_names)} entries")
        return x, float(t)

    def reset(self, x0: np.ndarray) -> np.ndarray:
        try:
            return self.state(self.request("reset", 10.0 + self.timeout_s, x0=[float(v) for v in x0]), "reset")[0]
        except Fault as err:
            raise UserError(f"--real {self.spec}: reset failed: {err}") from None

    def step(self, u: np.ndarray) -> tuple[np.ndarray, float]:
        return self.state(self.request("step", u=[float(v) for v in u]), "step")

    def stop(self) -> None:
        try:
            self.request("stop")
        except Fault:
            pass

    def trace(self) -> np.ndarray:
        return np.zeros((0, 0))

    def close(self) -> None:
        try:
            self.channel.send({"op": "close", "seq": self.seq + 1})
        except Fault:
            pass
        self.channel.close_fn()
