"""Independent compiled calls on the machine's cores.

XLA runs a compiled program on the thread that calls it and releases the GIL while it runs,
so calls from several Python threads run on several cores at once. Where a computation splits
into independent parts (the GP's outputs, the pi^a search's restarts), running the parts on
threads gives the same result as one after another, in less time."""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import jax


def cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:       # not Linux
        return os.cpu_count() or 1


def map_on_cores(fn, items, workers: int | None = None) -> list:
    """``[fn(item) for item in items]``, blocked until ready, on up to ``workers`` threads
    (default :func:`cores`); in order."""
    items = list(items)
    workers = min(len(items), workers or cores())
    run = lambda item: jax.block_until_ready(fn(item))  # noqa: E731
    if workers <= 1:
        return [run(item) for item in items]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(run, items))
