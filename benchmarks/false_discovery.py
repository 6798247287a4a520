"""No false discovery: ``python benchmarks/false_discovery.py [--plant pendulum_wall] [--seeds 0-9]``.

For each seed: pi^a found on the analytic model as training finds it, run once on the plant with
its unmodeled part made inert (so the approximate model is exact), with the plant's measurement
noise; the diagnosis inside the loop (``pirem.discovery.discover``) is forced on that rollout, and
must accept no effect. Prints one line per seed and the count."""
from __future__ import annotations

import argparse
import dataclasses

import jax
import numpy as np

from pirem import discovery, plant as plants, policy, search, system
from pirem.config import Config
from pirem.diagnose import Problem


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--plant", default="pendulum_wall")
    p.add_argument("--seeds", default="0-9")
    args = p.parse_args()
    lo, _, hi = args.seeds.partition("-")
    plant = plants.load(args.plant)
    exact = dataclasses.replace(plant, model=plants.without_unmodeled(plant))
    prob = Problem.for_plant(plant)
    false = 0
    seeds = range(int(lo), int(hi or lo) + 1)
    for seed in seeds:
        cfg = Config(seed=seed, progress=False)
        sim = system.for_plant(plant, cfg.approx_max_substep_s)
        pia = search.initial_policy(plant, cfg, sim, search.task_arrays(plant), jax.random.PRNGKey(seed)).params
        traj = plants.rollout(exact, policy.controller(pia, plant.task.u_max), np.random.default_rng(seed))
        found = discovery.discover(prob, [traj], seed)
        false += bool(found.accepted)
        print(f"seed {seed}: pi^a {'succeeds' if plants.succeeded(exact, traj) else 'fails'} on the exact plant; "
              f"accepted: {'; '.join(discovery.describe(e) for e in found.accepted) or 'none'}"
              f"{'; ' + found.error if found.error else ''}; rejected: "
              f"{', '.join(r['effect'] + ' (' + r['why'] + ')' for r in found.rejected) or 'none'}", flush=True)
    print(f"false discoveries: {false} of {len(seeds)} seeds")


if __name__ == "__main__":
    main()
