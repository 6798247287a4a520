"""A driver for tests: pirem.drivers.mjcf's session with one fault injected.

    python tests/support/faulty_driver.py PLANT MODE [STEP] [ONCE_FILE]

MODE: ok (unpaced, no fault); die (exit 3 at step STEP, a message on stderr); stale (stop
answering at step STEP); nan (answer NaN states from step STEP); garbage (a non-JSON hello);
wrong-state (a hello with other state names). With ONCE_FILE the fault happens only while that
file does not exist (it is created when the fault fires), so a resumed run meets a healthy driver.
"""
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from pirem import plant as plants  # noqa: E402
from pirem.drivers.mjcf import Session  # noqa: E402


def main():
    path, mode = sys.argv[1], sys.argv[2]
    at = int(sys.argv[3]) if len(sys.argv) > 3 else 0
    once = sys.argv[4] if len(sys.argv) > 4 else None
    if once and os.path.exists(once):
        mode = "ok"
    session, steps = Session(plants.load(path), pace=0.0), 0
    for line in sys.stdin:
        msg = json.loads(line)
        reply = session.handle(msg)
        if msg["op"] == "hello" and mode == "garbage":
            print("HELLO I AM A ROBOT", flush=True)
            continue
        if msg["op"] == "hello" and mode == "wrong-state":
            reply["state_names"] = ["a", "b"]
        if msg["op"] == "step":
            steps += 1
            if steps >= at and mode in ("die", "stale", "nan"):
                if once:
                    open(once, "w").close()
                if mode == "die":
                    print("driver: motor controller lost power", file=sys.stderr, flush=True)
                    os._exit(3)
                if mode == "stale":
                    time.sleep(60)
                reply["x"] = [float("nan")] * len(reply["x"])
        if reply is None:
            return
        print(json.dumps(reply), flush=True)


if __name__ == "__main__":
    main()
