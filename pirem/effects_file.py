"""Effects read back from a ``pirem.diagnose`` report.json (``--approx-effects``)."""
from __future__ import annotations

import json
import os

import numpy as np

from pirem import approx
from pirem.effects import KINDS, Effect, from_params
from pirem.errors import UserError


def load_effects(path: str, model: approx.ApproxModel) -> list[Effect]:
    """The accepted effects of a report.json, checked against the approximate model."""
    if not os.path.isfile(path):
        raise UserError(f"--approx-effects {path}: no such file; pass a report.json written by pirem.diagnose")
    try:
        with open(path) as f:
            rep = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError):
        raise UserError(f"--approx-effects {path}: not a pirem.diagnose report (not JSON)") from None
    if not isinstance(rep, dict) or not isinstance(rep.get("effects"), list):
        raise UserError(f"--approx-effects {path}: not a pirem.diagnose report (no 'effects' list)")
    if rep.get("approx") not in (None, model.name):
        raise UserError(f"--approx-effects {path}: the report is for approximate model '{rep.get('approx')}', "
                        f"the plant's is '{model.name}'")
    out = []
    for k, e in enumerate(rep["effects"]):
        if not isinstance(e, dict):
            raise UserError(f"--approx-effects {path}: effect {k + 1} is not an object with effect, joint, params")
        joint, p = e.get("joint"), e.get("params", {})
        if not isinstance(joint, str) or joint not in model.joints:
            raise UserError(f"--approx-effects {path}: effect {k + 1} acts on joint '{joint}', which model "
                            f"'{model.name}' does not have ({', '.join(model.joints)})")
        if not isinstance(p, dict):
            raise UserError(f"--approx-effects {path}: effect {k + 1}'s params is not an object")
        for key, v in p.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and not (np.isfinite(v) and abs(v) <= 1e6):
                raise UserError(f"--approx-effects {path}: effect {k + 1} ('{e.get('effect')}') has {key} = {v}; "
                                f"it must be a finite number within +-1e6")
        try:
            out.append(from_params(e.get("effect"), joint, p, e.get("actuator")))
        except (KeyError, ValueError, TypeError) as err:
            raise UserError(f"--approx-effects {path}: effect {k + 1} ('{e.get('effect')}') is malformed: "
                            f"{err}; valid kinds: {', '.join(KINDS)}") from None
    return out
