"""``RUN_DIR/index.html``: one page per run of ``pirem.train`` — the plant and method, the outcome,
every real rollout, what discovery found after each (effects with their 95 % intervals, held-out
errors before and after, what was rejected and why), the plots and the videos rendered of it.

Written at the end of every run (:func:`pirem.loop.finish`), again by ``pirem.render`` when it
adds a video, and by ``python -m pirem.report RUN_DIR`` for runs made before.
"""
from __future__ import annotations

import glob
import json
import os

from pirem import pages, runs
from pirem.errors import UserError
from pirem.pages import esc, num
from pirem.pages.diagnosis import mjcf_diff

PAGE = "index.html"


def effects_table(entries) -> str:
    rows = [[esc(e.get("effect")), esc(e.get("joint") or e.get("actuator") or ""), pages.effect_params(e),
             num(e.get("evidence", {}).get("bic_gain")), num(e.get("evidence", {}).get("share_explained")),
             f"<code>{esc(e.get('mjcf', ''))}</code>"] for e in entries]
    return pages.table(["effect", "on", "parameters [95 % interval]", "BIC gain", "share explained", "MJCF"],
                       rows, wrap=(2, 5))


def discovery_section(run_dir: str, n_rollouts: int, plant_file: str | None) -> str:
    parts = []
    for n in range(1, n_rollouts + 1):
        found = runs.load_discovery(run_dir, n)
        if found is None:
            continue
        acc, rej = found.get("accepted", []), found.get("rejected", [])
        head = (f"<h3>After rollout {n}</h3><p>{num(found.get('seconds'))} s; held-out error "
                f"{num(found.get('error_before'))} → {num(found.get('error_after'))}"
                + (f"; π<sup>a</sup> re-planned in {num(found.get('replan_s'))} s, succeeding in "
                   f"{num(100 * found['replan_model_success_rate'], 3)} % of simulated rollouts"
                   if found.get("replan_model_success_rate") is not None else "") + "</p>")
        if found.get("error"):
            head += f"<p class=bad>{esc(found['error'])}</p>"
        body = effects_table(acc) if acc else "<p>No effect accepted: nothing the data carries.</p>"
        diff = mjcf_diff(plant_file, acc) if acc and plant_file else ""
        if diff:
            body += "<p>The plant's MJCF with them:</p>" + diff
        if rej:
            body += "<p>Rejected:</p>" + pages.table(
                ["effect", "on", "why"], [[esc(r.get("effect")), esc(r.get("joint")), esc(r.get("why"))] for r in rej],
                wrap=(2,))
        parts.append(head + body)
    if not parts:
        return ""
    return "<h2>Discovery</h2>" + "".join(parts)


def rollouts_table(rows) -> str:
    out = []
    for r in rows:
        ok = r.get("success")
        out.append([pages.field(f"rollout_{r['rollout']}_cost", num(r.get("real_cost"), 4)),
                    f'<span class={"ok" if ok else "bad"}>{"yes" if ok else "no"}</span>', esc(r.get("status", "")),
                    num(r.get("predicted_J"), 4), num(r.get("rms_prediction_error")), num(r.get("n_data")),
                    esc(r.get("gp") or "–"), num(r.get("gp_fit_s")), num(r.get("policy_opt_s")), num(r.get("wall_s")),
                    esc("; ".join(r.get("model_effects", [])))])
        out[-1].insert(0, str(r["rollout"]))
    return pages.table(["n", "real cost", "success", "status", "predicted J", "RMS pred. err.", "data", "GP",
                        "GP fit [s]", "policy opt [s]", "wall [s]", "model effects"], out, wrap=(11,))


def videos(run_dir: str, conf: dict) -> list[str]:
    """The videos pirem.render wrote of this run (render/RUN_NAME/*.mp4, from the directory it
    was trained in or this one), as paths relative to the run directory."""
    name = os.path.basename(os.path.normpath(run_dir))
    found = []
    for root in dict.fromkeys([os.getcwd(), conf.get("cwd", "")]):
        for f in sorted(glob.glob(os.path.join(root, "render", name, "*.mp4"))):
            if os.path.abspath(f) not in map(os.path.abspath, found):
                found.append(f)
    return [os.path.relpath(os.path.abspath(f), os.path.abspath(run_dir)) for f in found]


def html_of(run_dir: str) -> str:
    conf = runs.read_run_config(os.path.join(run_dir, runs.CONFIG))
    s = runs.read_json(os.path.join(run_dir, runs.SUMMARY))
    try:
        rows = runs.load_metrics(run_dir)
        assert all(isinstance(r, dict) and isinstance(r.get("rollout"), int) for r in rows)
    except (OSError, ValueError, AssertionError):
        raise UserError(f"{run_dir}/{runs.METRICS}: unreadable or not pirem's; {runs.DAMAGED}") from None
    version = conf.get("code_version", {})
    title = f"{os.path.basename(str(s.get('plant', conf['plant'])))} · {s.get('method')} · seed {s.get('seed')}"
    solved = bool(s.get("solved"))
    body = [f"<h1>{esc(title)}</h1>",
            f"<p class=muted>{esc(conf['plant'])} on <code>{esc(conf.get('real', 'mjcf'))}</code>; approximate "
            f"model {esc(conf.get('approx_model', ''))}; code {esc(version.get('git_commit', '?'))[:10]}"
            f"{' (dirty)' if version.get('dirty') else ''}</p>",
            pages.cards([
                ("outcome", f'<span class={"ok" if solved else "bad"}>{"solved" if solved else "NOT solved"}</span>',
                 "solved"),
                ("real rollouts", num(s.get("rollouts")), "rollouts"),
                ("eval success", num(s.get("eval_success_rate")), "eval_success_rate"),
                ("experience [s]", num(s.get("real_experience_s")), "real_experience_s"),
                ("simulation [s]", num(s.get("simulation_time_s")), "simulation_time_s"),
                ("learning [s]", num(s.get("learning_time_s")), "learning_time_s"),
                ("wall [s]", num(s.get("wall_time_s")), "wall_time_s")]),
            "<h2>Real rollouts</h2>", rollouts_table(rows)]
    if s.get("discovered_effects"):
        body.append("<p>In the approximate model at the end: " + "; ".join(
            esc(f"{e.get('effect')} on {e.get('joint')}") for e in s["discovered_effects"]) + "</p>")
    try:
        plant_file = runs.plant_file(conf, run_dir)
    except UserError:
        plant_file = None
    body.append(discovery_section(run_dir, len(rows), plant_file))
    pngs = sorted(glob.glob(os.path.join(run_dir, "plots", "*.png")))
    if pngs:
        body.append("<h2>Plots</h2>" + "".join(pages.image(p, os.path.basename(p)) for p in pngs))
    vids = videos(run_dir, conf)
    if vids:
        body.append("<h2>Video</h2>" + "".join(pages.video(v) for v in vids))
    body.append("<h2>Settings</h2><details><summary>config.json's settings</summary><pre>"
                + esc(json.dumps(conf.get("config", {}), indent=1)) + "</pre></details>")
    return pages.page(title, "".join(body))


def write(run_dir: str) -> str:
    """RUN_DIR/index.html of a finished run; UserError (one line, nothing written) when run_dir
    is not one: missing, not written by pirem, or without its summary.json (unfinished)."""
    if not os.path.isdir(run_dir):
        raise UserError(f"{run_dir}: no such directory; pass a pirem.train run directory")
    if not os.path.isfile(os.path.join(run_dir, runs.CONFIG)):
        raise UserError(f"{run_dir}: not a pirem run directory (no config.json)")
    if not os.path.isfile(os.path.join(run_dir, runs.SUMMARY)):
        raise UserError(f"{run_dir}: the run is unfinished (no summary.json); finish it with "
                        f"python -m pirem.train --resume {run_dir}")
    return pages.write(os.path.join(run_dir, PAGE), html_of(run_dir))


def refresh(run_dir: str) -> None:
    """The page rewritten (after a video was added); a run that cannot have one is left as it is."""
    try:
        write(run_dir)
    except (OSError, UserError, ValueError, KeyError):
        pass
