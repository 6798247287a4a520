"""``python -m pirem.train PLANT``: PI-REM (Algorithm 1 of the paper, :mod:`pirem.loop`) on an
MJCF plant, or the baselines PILCO and PILCO+pi^a (``--method``). PLANT is an MJCF file or the
name of a shipped plant (``pendulum_wall``, ``cartpole_spring``, ...).

    1: learn pi^a on the approximate model            -> loop.prepare (search.find_pia)
    2: targets Delta x_g,t = x_g - x^a_t; pi^1 = pi^a  -> loop.prepare
    3: while the task is not learned:                 -> loop.run
    4:     apply pi^n to the real robot                -> loop.real_rollout
    5:     X^d = X^r - X^a                             -> loop.Method.data
    6:     learn the residual GP (eq. 7)               -> dataset.fit_gp
    7-10:  improve pi by gradients on eqs. (11)-(12)   -> loop.improve
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import os
import sys

from pirem import config, jax_cache, plant as plants, profile, runs
from pirem.config import Config, from_dict as config_from_dict, with_overrides
from pirem.discovery import with_effects
from pirem.effects import IN_MJMODEL, kind
from pirem.effects_file import load_effects
from pirem.errors import ArgumentParser, UserError, exits_cleanly
from pirem.loop import METHODS, get_method, run


def parse_args(argv):
    p = ArgumentParser(prog="python -m pirem.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("plant", nargs="?", help="MJCF plant with its task, e.g. models/pendulum_wall.xml, a task "
                                            "file (TOML, pirem/taskfile.py), or a shipped plant's name")
    p.add_argument("--real", metavar="SYSTEM", default=None,
                   help="the real system rollouts run on (docs/real.md): mjcf (the plant's MJCF, default), "
                        "gymnasium:ID, MODULE:FACTORY, driver:'COMMAND' or tcp:HOST:PORT")
    p.add_argument("--resume", metavar="RUN_DIR",
                   help="continue a killed run from its completed rollouts (its plant, method and "
                        "settings come from its config.json); with --max-rollouts N, also extend a "
                        "finished run that stopped unsolved at its max_rollouts to N rollouts")
    p.add_argument("--method", default="pirem", metavar="{" + ",".join(METHODS) + "}",
                   help="pirem (default), or the baselines pilco / pilco+pia (PILCO from random "
                        "controls / from pi^a)")
    p.add_argument("--discover", dest="discover", action="store_const", const="on", default=None,
                   help="diagnose each failed rollout, add the effects the data carries to the approximate "
                        "model and re-plan pi^a on it (default for --method pirem; allowed with pilco+pia)")
    p.add_argument("--no-discover", dest="discover", action="store_const", const="off",
                   help="no diagnosis inside the loop")
    p.add_argument("--paper", action="store_true",
                   help="the paper's method exactly: no diagnosis inside the loop, and the residual GP of eq. (7) "
                        "with a zero prior mean (--no-discover --set gp.prior_mean=zero)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-rollouts", type=int, default=None, help="real rollouts at most (pi^a's included)")
    p.add_argument("--out", default=None, help="run directory (default runs/<plant>-pirem-seed<N>-<time>)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a setting of pirem.config.Config (GROUP.KEY for a group's), e.g. "
                        "--set improve.iters=500 (docs/config.md)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--approx-effects", metavar="REPORT_JSON",
                   help="add the effects of a pirem.diagnose report.json to the approximate model "
                        "(pi^a and the nominal trajectory then come from the corrected model)")
    p.add_argument("--video", action="store_true",
                   help="render the final rollout to render/<run-name>/rollout_NN.mp4 at the end "
                        "(python -m pirem.render; the GL backend is checked before training)")
    return p.parse_args(argv)


def resume_main(args) -> int:
    """--resume RUN_DIR: the run's own plant, method and settings, from its config.json."""
    d = args.resume
    cfg_file = os.path.join(d, "config.json")
    if not os.path.isfile(cfg_file):
        raise UserError(f"--resume {d}: not a run directory (no config.json)")
    conf = runs.read_run_config(cfg_file)
    extended = None
    summary_file = os.path.join(d, "summary.json")
    if os.path.isfile(summary_file):
        extended = _extension(d, summary_file, args.max_rollouts)
    elif args.max_rollouts is not None:
        n_done = len(runs.completed_rollouts(d))     # loads every rollout file: once
        if args.max_rollouts < n_done:
            raise UserError(f"--resume {d} --max-rollouts {args.max_rollouts}: the run already "
                            f"completed more rollouts than that; pass at least {n_done}")
    plant = plants.load(runs.plant_file(conf, d))
    if conf.get("approx_model", plant.approx.name) != plant.approx.name or \
            conf.get("derived_marks", plant.derived_marks) != plant.derived_marks:
        raise UserError(f"--resume {d}: the run used approximate model '{conf['approx_model']}'; "
                        f"resuming runs made with --approx-effects is not supported")
    cfg = config_from_dict(conf["config"])
    if args.max_rollouts is not None and args.max_rollouts != cfg.max_rollouts:
        cfg = dataclasses.replace(cfg, max_rollouts=args.max_rollouts)
        # the new cap goes into config.json first, so a kill from here on resumes to it
        conf = conf | {"config": config.as_dict(cfg),
                       "extensions": conf.get("extensions", []) + [
                           {"max_rollouts": args.max_rollouts, "code_version": runs.code_version(),
                            "previous_summary": extended}]}
        runs.RunDir(d).write_json("config.json", conf)
    if extended is not None:
        # kept, not deleted: the capped run's own summary
        os.replace(summary_file, os.path.join(d, f"summary.max{extended['max_rollouts']}.json"))
    if args.quiet:
        cfg = dataclasses.replace(cfg, progress=False)
    s = run(plant, cfg, None, plots=not args.no_plots, method=conf["method"], resume=d, extended=extended,
            real=args.real or conf.get("real"))
    print(f"{'solved' if s['solved'] else 'NOT solved'} in {s['rollouts']} real rollouts "
          f"({s['real_experience_s']:.0f} s of experience); run directory: {s['run_dir']}")
    return 0


def _extension(d: str, summary_file: str, max_rollouts: int | None) -> dict:
    """The summary of a finished run that ``--resume d --max-rollouts N`` may extend, or a
    UserError saying why it may not."""
    prev = runs.read_json(summary_file)
    if not isinstance(prev.get("solved"), bool) or not isinstance(prev.get("rollouts"), int):
        raise UserError(f"{summary_file}: fields 'solved' and 'rollouts' are missing or mistyped; {runs.DAMAGED}")
    if max_rollouts is None:
        raise UserError(f"--resume {d}: the run is finished (summary.json exists); nothing to resume "
                        f"(add --max-rollouts N to extend a run that stopped unsolved)")
    if prev["solved"]:
        raise UserError(f"--resume {d} --max-rollouts {max_rollouts}: the run solved the task in "
                        f"{prev['rollouts']} rollouts; nothing to extend")
    if max_rollouts <= prev["rollouts"]:
        raise UserError(f"--resume {d} --max-rollouts {max_rollouts}: the run already has "
                        f"{prev['rollouts']} rollouts; pass more than that to extend it")
    return prev


def with_approx_effects(plant: plants.Plant, report: str) -> plants.Plant:
    """The plant with its approximate model corrected by the effects of a diagnosis report."""
    effs = load_effects(report, plant.approx)
    with open(report, "rb") as f:
        tag = "effects-" + hashlib.sha1(f.read()).hexdigest()[:10]
    print(f"approximate model '{plant.approx.name}' + {len(effs)} effect(s) from {report}: "
          + (", ".join(f"{e.kind} on {e.joint}" for e in effs) or "none"))
    held = [e.kind for e in effs if not kind(e.kind).in_approx]
    if held:
        raise UserError(f"--approx-effects {report}: the report has an {held[0]}, which the approximate model "
                        f"pi^a is planned on cannot hold (no control history); remove that effect from the report")
    odd = [e.kind for e in effs if e.kind not in IN_MJMODEL]
    if plant.derived is not None and odd:
        raise UserError(f"--approx-effects {report}: {plant.path} derives its approximate model from the file, "
                        f"whose MjModel cannot hold a {odd[0]}; add it to the MJCF (the report's 'mjcf' line)")
    return with_effects(plant, effs, tag, f"with the effects of {report}")


@exits_cleanly
def main(argv=None):
    args = parse_args(argv)
    runs.die_with_parent()
    jax_cache.enable()
    profile.listen()
    if args.resume:
        return resume_main(args)
    if not args.plant:
        raise UserError("pass an MJCF plant or a task file, e.g. python -m pirem.train models/pendulum_wall.xml, "
                        "or --resume RUN_DIR")
    get_method(args.method)
    plant = plants.load(args.plant)
    if args.approx_effects:
        plant = with_approx_effects(plant, args.approx_effects)
    if args.paper and args.discover == "on":
        raise UserError("--paper with --discover: the paper's method has no diagnosis inside the loop; pass one")
    flags = {"seed": args.seed, "max_rollouts": args.max_rollouts, "discover": "off" if args.paper else args.discover,
             "progress": False if args.quiet else None, **({"gp.prior_mean": "zero"} if args.paper else {})}
    cfg = config.replace(with_overrides(Config(), args.set), {k: v for k, v in flags.items() if v is not None})
    backend = None
    if args.video:
        from pirem import render  # no MuJoCo GL context here: the video is made in a subprocess

        backend = render.find_gl_backend()
    print("\n".join(plants.describe_task(plant)), flush=True)
    s = run(plant, cfg, args.out, plots=not args.no_plots, method=args.method, real=args.real)
    print(f"{'solved' if s['solved'] else 'NOT solved'} in {s['rollouts']} real rollouts "
          f"({s['real_experience_s']:.0f} s of experience); simulation {s['simulation_time_s']:.1f} s, "
          f"learning {s['learning_time_s']:.1f} s, wall {s['wall_time_s']:.1f} s"
          + (f"; eval success {s['eval_success_rate']:.0%}" if s["eval_success_rate"] is not None else ""))
    print(f"run directory: {s['run_dir']}")
    if backend is not None:
        return render.render_in_subprocess(s["run_dir"], backend, ["--rollout", "last"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
