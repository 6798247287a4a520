"""The diagnosis in words: the summary printed on stdout."""
from __future__ import annotations

from pirem.diagnose.criteria import HORIZON_S

# --- report -----------------------------------------------------------------------------------

def summary_text(rep: dict) -> str:
    lines = [f"approximate model '{rep['approx']}' ({rep['approx_source']}): "
             f"{len(rep['train'])} training / {len(rep['test'])} test recordings, "
             f"{rep['n_transitions']} training transitions"]
    if rep["mismatch"]:
        w = rep["mismatch"][0]
        lines.append(f"mismatch: {rep['n_mismatch_windows']} windows beyond noise; strongest in {w['trajectory']} "
                     f"{w['t_start']:.2f}-{w['t_end']:.2f} s on {w['coordinate']} "
                     f"(in [{w['region'][0]:.3g}, {w['region'][1]:.3g}])")
    else:
        lines.append("mismatch: none beyond the noise")
    for key, ex in rep.get("excluded", {}).items():
        why = ("a filter's activation is rebuilt from the first command, held: unknown before five time constants"
               if key == "activation_settling" else "the model's step is not smooth there")
        lines.append(f"left out of the fit: {ex['transitions']} of {ex['of']} transitions at {key.replace(':', ' ')} "
                     f"({why})")
    if rep.get("still_joints"):
        lines.append(f"still joints (never move; no effects sought, not in the held-out metric): "
                     f"{', '.join(rep['still_joints'])}")
    cols = rep.get("columns", {})
    if cols.get("ignored"):
        lines.append(f"columns ignored (not the model's): {', '.join(cols['ignored'])}")
    if cols.get("filled"):
        lines.append(f"columns not recorded, filled with the joint at rest: {', '.join(cols['filled'])}")
    if not rep["effects"]:
        lines.append("effects: none (the approximate model explains the training data)")
    for k, e in enumerate(rep["effects"], 1):
        ps = []
        for key, v in e["params"].items():
            if isinstance(v, str):
                ps.append(f"{key} {v}")
            else:
                iv = e["interval_95"].get(key)
                unit = e["units"].get(key, "")
                ps.append(f"{key} {v:.4g} {unit}" + (f" [{iv[0]:.4g}, {iv[1]:.4g}]" if iv else ""))
        lines.append(f"effect {k}: {e['effect']} on {e['coordinate']}: {', '.join(ps)}; excited in "
                     f"{e['excited_trajectories']}/{e['of_trajectories']} trajectories; BIC gain "
                     f"{e['evidence']['bic_gain']:.0f}, explains {_share(e['evidence']['share_explained'])} "
                     f"of the residual")
        lines.append(f"  MJCF: {e['mjcf']}")
        if e.get("at_bound"):
            lines.append(f"  at its physical bound: {', '.join(e['at_bound'])} (the data push past it)")
        for a in e.get("alternatives", []):
            how = "explained almost as well, and the held-out data better," if a.get("heldout_better") \
                else "equally well explained"
            lines.append(f"  {how} by {a['effect']} on {a['coordinate']} "
                         f"({', '.join(f'{k} {v:.4g}' for k, v in a['params'].items() if not isinstance(v, str))}; "
                         f"held-out {a['heldout_after']:.4g}): {a['separate_by']}")
    for u in rep["unexplained"]:
        if "n_windows" in u:
            lines.append(f"unexplained: {u['n_windows']} windows still beyond noise after the correction "
                         f"(left to the residual GP)")
        else:
            lines.append(f"unexplained: {u['why']} (left to the residual GP)")
    f = rep["fit"]
    gp = f" ; residual GP only {f['residual_gp']:.3f}" if "residual_gp" in f else ""
    lines.append(f"held-out {HORIZON_S:g} s prediction error (normalized RMSE): approximate {f['before']:.3f} -> "
                 f"corrected {f['after']:.3f} ({f['improvement']:.1f}x){gp}")
    return "\n".join(lines)




def _share(f: float) -> str:
    """A share as a percentage, with a decimal below 10 % (a second effect's 0.4 % is not 0 %)."""
    return f"{f:.0%}" if f >= 0.1 else f"{f:.1%}"
