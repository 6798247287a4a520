"""``GRID/index.html`` of a ``pirem.experiments`` grid: Tables 1-2 (and their discovery
columns), the figures, and every cell — finished (a link to its own page), failed (its error) or
unfinished — from the grid's own files (``table*.md``, ``fig*.png``, ``grid.json``, ``cells/``).
"""
from __future__ import annotations

import glob
import json
import os

from pirem import pages, runs
from pirem.pages import esc, num, run as run_page

PAGE = "index.html"


def md_table(path: str) -> str:
    """A pipe table of a table*.md (its title line as a heading) as HTML."""
    with open(path) as f:
        lines = [ln.rstrip("\n") for ln in f]
    title = next((ln.lstrip("# ") for ln in lines if ln.startswith("#")), os.path.basename(path))
    rows = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in lines if ln.strip().startswith("|")]
    rows = [r for r in rows if not all(set(c) <= set("-: ") for c in r)]
    if not rows:
        return ""
    notes = "".join(f"<p class=muted>{esc(ln)}</p>" for ln in lines if ln.strip() and not ln.startswith(("#", "|")))
    return f"<h2>{esc(title)}</h2>" + pages.table(rows[0], [[esc(c) for c in r] for r in rows[1:]]) + notes


def cells(out: str) -> list[dict]:
    """Every cell directory of the grid with its state: done (summary.json), failed
    (failed.json) or unfinished; and grid.json's seconds where it has them."""
    seconds = {}
    gp = os.path.join(out, "grid.json")
    if os.path.isfile(gp):
        with open(gp) as f:
            for r in json.load(f).get("cells", []):
                c = r.get("cell", {})
                seconds[(c.get("setting"), c.get("method"), f"seed{c.get('seed')}")] = r.get("seconds")
    found = []
    for d in sorted(glob.glob(os.path.join(out, "cells", "*", "*", "seed*"))):
        setting, method, seed = d.split(os.sep)[-3:]
        rec = {"setting": setting, "method": method, "seed": seed, "dir": d,
               "seconds": seconds.get((setting, method, seed))}
        if os.path.isfile(os.path.join(d, runs.SUMMARY)):
            rec |= {"state": "done", "summary": runs.read_json(os.path.join(d, runs.SUMMARY))}
        elif os.path.isfile(os.path.join(d, "failed.json")):
            rec |= {"state": "failed", "error": runs.read_json(os.path.join(d, "failed.json")).get("error", "")}
        else:
            rec |= {"state": "unfinished"}
        found.append(rec)
    return found


def html_of(out: str) -> str:
    cs = cells(out)
    body = [f"<h1>grid {esc(os.path.basename(os.path.normpath(out)))}</h1>",
            pages.cards([("cells", num(len(cs)), "n_cells"),
                         ("done", num(sum(c["state"] == "done" for c in cs)), "n_done"),
                         ("failed", num(sum(c["state"] == "failed" for c in cs)), "n_failed"),
                         ("unfinished", num(sum(c["state"] == "unfinished" for c in cs)), "n_unfinished")])]
    body += [md_table(p) for p in sorted(glob.glob(os.path.join(out, "table*.md")))]
    rows = []
    for c in cs:
        s = c.get("summary", {})
        page = os.path.join(c["dir"], run_page.PAGE)
        link = (f'<a href="{esc(os.path.relpath(page, out))}">page</a>' if os.path.isfile(page) else "–")
        state = {"done": "ok", "failed": "bad"}.get(c["state"], "muted")
        rows.append([esc(c["setting"]), esc(c["method"]), esc(c["seed"]), f"<span class={state}>{c['state']}</span>",
                     num(s.get("rollouts")), num(s.get("solved")) if s else "–", num(s.get("eval_success_rate")),
                     num(c.get("seconds")), esc(c.get("error", "")), link])
    body.append("<h2>Cells</h2>" + pages.table(["setting", "method", "seed", "state", "rollouts", "solved", "eval",
                                                 "seconds", "error", "page"], rows, wrap=(8,)))
    figs = sorted(glob.glob(os.path.join(out, "fig*.png")))
    if figs:
        body.append("<h2>Figures</h2>" + "".join(pages.image(p, os.path.basename(p)) for p in figs))
    return pages.page(f"grid {os.path.basename(os.path.normpath(out))}", "".join(body))


def write(out: str) -> str:
    """The grid's page; each finished cell's own page first, where it has none."""
    for c in cells(out):
        if c["state"] == "done" and not os.path.isfile(os.path.join(c["dir"], run_page.PAGE)):
            run_page.write(c["dir"])
    return pages.write(os.path.join(out, PAGE), html_of(out))
