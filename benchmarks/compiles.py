"""Which programs a run traces, lowers and compiles: ``python benchmarks/compiles.py [PLANT]
[--cold] [--seed 0] [--top 20] [-- TRAIN ARGS...]``.

Runs ``python -m pirem.train PLANT`` in this process with JAX's compile log on and sums, per
jitted function (a ``jit(name)``, or a primitive run eagerly), how many times it was traced,
lowered to MLIR and compiled by XLA (a persistent-cache hit counts as a compile, at the cost
of reading it), and the seconds of each. ``--cold`` gives the run an empty compilation cache
(the first run after install). A primitive run eagerly (``add``, ``broadcast_in_dim``;
``stage`` is ``jnp.asarray`` of a numpy array) is a program of its own and has its own row.
The run's directory goes to a temporary folder unless ``--out`` is among the train arguments.
"""
from __future__ import annotations

import argparse
import collections
import logging
import os
import re
import runpy
import sys
import tempfile
import time

KINDS = {"tracing + transforming": "trace", "tracing": "trace", "jaxpr to MLIR module conversion": "lower",
         "XLA compilation of": "XLA"}
PATTERN = re.compile(r"Finished (tracing \+ transforming|tracing|jaxpr to MLIR module conversion|XLA compilation of) "
                     r"(?:jit\()?([^\s)]+)\)?.* in ([0-9.e+-]+) sec")


class Tally(logging.Handler):
    """Counts and seconds per (function, kind) from JAX's compile log."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.count, self.seconds = collections.Counter(), collections.Counter()

    def emit(self, record):
        m = PATTERN.search(record.getMessage())
        if m:
            key = (m.group(2), KINDS[m.group(1)])
            self.count[key] += 1
            self.seconds[key] += float(m.group(3))


def table(tally: Tally, top: int) -> str:
    per_fn = collections.defaultdict(lambda: {"trace": 0.0, "lower": 0.0, "XLA": 0.0, "n": 0})
    for (fn, kind), s in tally.seconds.items():
        per_fn[fn][kind] += s
        if kind == "lower":
            per_fn[fn]["n"] += tally.count[(fn, kind)]
    rows = sorted(per_fn.items(), key=lambda kv: -(kv[1]["trace"] + kv[1]["lower"] + kv[1]["XLA"]))
    lines = [f"{'function':28s} {'programs':>8s} {'trace s':>8s} {'lower s':>8s} {'XLA s':>8s}"]
    for fn, r in rows[:top]:
        lines.append(f"{fn:28s} {r['n']:8d} {r['trace']:8.2f} {r['lower']:8.2f} {r['XLA']:8.2f}")
    tot = {k: sum(r[k] for r in per_fn.values()) for k in ("n", "trace", "lower", "XLA")}
    lines.append(f"{f'total ({len(rows)} functions)':28s} {tot['n']:8d} {tot['trace']:8.2f} {tot['lower']:8.2f} "
                 f"{tot['XLA']:8.2f}")
    return "\n".join(lines)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    ours, train_args = (argv[: argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    p = argparse.ArgumentParser(prog="python benchmarks/compiles.py")
    p.add_argument("plant", nargs="?", default="models/pendulum_wall.xml")
    p.add_argument("--cold", action="store_true", help="an empty compilation cache (the first run after install)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--top", type=int, default=20)
    args = p.parse_args(ours)
    if args.cold:
        os.environ["PIREM_JAX_CACHE"] = tempfile.mkdtemp(prefix="pirem-jax-cache-")
    if "--out" not in train_args:
        train_args += ["--out", os.path.join(tempfile.mkdtemp(prefix="pirem-compiles-"), "run")]
    import jax

    jax.config.update("jax_log_compiles", True)
    tally = Tally()
    for name in ("jax._src.dispatch", "jax._src.interpreters.pxla", "jax._src.compiler", "jax._src.pjit"):
        log = logging.getLogger(name)
        log.setLevel(logging.DEBUG)
        log.addHandler(tally)
        log.propagate = False
    sys.argv = ["pirem.train", args.plant, "--seed", str(args.seed), "--quiet", *train_args]
    t = time.perf_counter()
    try:
        runpy.run_module("pirem.train", run_name="__main__")
    except SystemExit as e:
        if e.code:
            raise
    elapsed = time.perf_counter() - t
    print(f"\n{args.plant} seed {args.seed}{' (cold cache)' if args.cold else ''}: {elapsed:.1f} s from the "
          f"start of pirem.train to its end")
    print(table(tally, args.top))


if __name__ == "__main__":
    main()
