"""``python -m pirem.diagnose``: read recordings, diagnose, write report.json and plots."""
from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time

import numpy as np

from pirem import jax_cache, recordings
from pirem.diagnose.core import diagnose
from pirem.diagnose.plots import plots
from pirem.diagnose.problem import resolve_approx
from pirem.diagnose.report import summary_text
from pirem.errors import ArgumentParser, UserError, exits_cleanly
from pirem.pages import diagnosis as diagnosis_page


def parse_args(argv):
    p = ArgumentParser(prog="python -m pirem.diagnose", description=__doc__.split("\n\n")[0].strip("`"),
                                epilog="Recordings: CSV/.npz files with t, the state columns and u "
                                       "(see pirem/recordings.py).")
    p.add_argument("--approx", required=True,
                   help="approximate model name (pendulum, cartpole), an MJCF plant path or a task file (TOML)")
    p.add_argument("--train", required=True, help="directory of recordings to fit")
    p.add_argument("--test", required=True, help="directory of recordings used only to score")
    p.add_argument("--out", help="output directory (default runs/diagnose-<time>); must not exist or be empty")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.add_argument("--no-gp", action="store_true", help="skip the residual-GP comparison")
    p.add_argument("--no-plots", action="store_true")
    return p.parse_args(argv)


@exits_cleanly
def main(argv=None):
    args = parse_args(argv)
    jax_cache.enable()
    prob = resolve_approx(args.approx)
    names = prob.model.state_names
    train = recordings.load_dir(args.train, names, "--train", prob.controls, prob.still_values)
    test = recordings.load_dir(args.test, names, "--test", prob.controls, prob.still_values)
    out = args.out or os.path.join("runs", f"diagnose-{time.strftime('%Y%m%d-%H%M%S')}")
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
        raise UserError(f"--out {out}: exists and is not an empty directory; pass a new one")
    try:
        dg = diagnose(prob, train, test, seed=args.seed, with_gp=not args.no_gp, log=print)
    except (np.linalg.LinAlgError, FloatingPointError) as err:
        raise UserError(f"--train {args.train}: the fit failed numerically ({str(err).strip() or type(err).__name__}); "
                        f"check the recordings' scale and that they excite the model (not constant)") from None
    rep = dict(dg.report)
    parent = os.path.dirname(os.path.abspath(out))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".diagnose-", dir=parent)
    try:
        figs = [] if args.no_plots else plots(dg, prob, train, test, tmp)
        rep["plots"] = [os.path.basename(f) for f in figs]
        with open(os.path.join(tmp, "report.json"), "w") as f:
            json.dump(rep, f, indent=2)
        diagnosis_page.write(tmp, rep)
        if os.path.isdir(out):
            os.rmdir(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    print(summary_text(rep))
    print(f"report: {os.path.join(out, 'report.json')} (+ {len(figs)} plots; the page "
          f"{os.path.join(out, diagnosis_page.PAGE)}) in {rep['seconds']['total']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
