"""``report.html`` beside a diagnosis's ``report.json`` (``python -m pirem.diagnose``): the
findings with units and intervals, the mismatch windows, the residual analysis, the held-out
comparison, the explanations the data cannot separate, the plots, and the MJCF change as a
unified diff against the model the diagnosis was given.
"""
from __future__ import annotations

import difflib
import os
import re
import xml.etree.ElementTree as ET

from pirem import pages
from pirem.pages import esc, num

PAGE = "report.html"
SHOWN_WINDOWS = 12   # mismatch windows listed (the strongest)


def mjcf_diff(source: str, effects) -> str:
    """A unified diff of the MJCF file ``source`` with each effect's ``mjcf`` element merged into
    the element of the same tag and name (its attributes set); an element the file lacks is
    listed as added at the end. '' when ``source`` is not an MJCF file or nothing changes."""
    if not (isinstance(source, str) and source.endswith(".xml") and os.path.isfile(source)):
        return ""
    with open(source) as f:
        old = f.read()
    new = old
    for e in effects:
        try:
            el = ET.fromstring(e.get("mjcf", ""))
        except ET.ParseError:
            continue
        name = el.get("name")
        pat = re.compile(rf'<{el.tag}\b[^>]*\bname="{re.escape(name or "")}"[^>]*?/?>') if name else None
        m = pat.search(new) if pat else None
        if m is None:
            new += f"\n<!-- add: -->\n{e['mjcf']}\n"
            continue
        tag = m.group(0)
        for k, v in el.attrib.items():
            if k == "name":
                continue
            if re.search(rf'\b{k}="[^"]*"', tag):
                tag = re.sub(rf'\b{k}="[^"]*"', f'{k}="{v}"', tag)
            else:
                tag = re.sub(r"\s*(/?>)$", f' {k}="{v}"\\1', tag)
        new = new[:m.start()] + tag + new[m.end():]
    if new == old:
        return ""
    lines = difflib.unified_diff(old.splitlines(), new.splitlines(), source, source + " (corrected)", lineterm="", n=2)
    out = []
    for ln in lines:
        cls = "add" if ln.startswith("+") and not ln.startswith("+++") else \
            "del" if ln.startswith("-") and not ln.startswith("---") else ""
        out.append(f'<span class="{cls}">{esc(ln)}</span>' if cls else esc(ln))
    return "<pre>" + "\n".join(out) + "</pre>"


def effects_rows(effects):
    rows = []
    for k, e in enumerate(effects, 1):
        ev = e.get("evidence", {})
        alts = "; ".join(f"{a.get('effect')} on {a.get('coordinate')} (held-out {num(a.get('heldout_after'))}): "
                         f"{a.get('separate_by', '')}" for a in e.get("alternatives", []))
        rows.append([str(k), esc(e.get("effect")), esc(e.get("coordinate") or e.get("joint", "")),
                     pages.effect_params(e),
                     f"{num(e.get('excited_trajectories'))}/{num(e.get('of_trajectories'))}",
                     num(ev.get("bic_gain")), num(ev.get("share_explained")), esc(alts) or "–"])
    return rows


def html_of(out_dir: str, rep: dict) -> str:
    f = rep.get("fit", {})
    title = f"diagnosis: {rep.get('approx')} ({os.path.basename(str(rep.get('approx_source', '')))})"
    body = [f"<h1>{esc(title)}</h1>",
            f"<p class=muted>{esc(rep.get('approx_source'))}: {len(rep.get('train', []))} training and "
            f"{len(rep.get('test', []))} test recordings, {num(rep.get('n_transitions'))} transitions</p>",
            pages.cards([("effects", num(len(rep.get("effects", []))), "n_effects"),
                         ("mismatch windows", num(rep.get("n_mismatch_windows")), "n_mismatch_windows"),
                         ("held-out error before", num(f.get("before")), "fit_before"),
                         ("after", num(f.get("after")), "fit_after"),
                         ("residual GP only", num(f.get("residual_gp")), "fit_residual_gp")]),
            f"<p class=muted>{esc(f.get('metric', ''))}</p>", "<h2>Effects</h2>"]
    effs = rep.get("effects", [])
    body.append(pages.table(["#", "effect", "on", "parameters [95 % interval]", "excited in", "BIC gain",
                             "share explained", "alternatives the data cannot separate"],
                            effects_rows(effs), wrap=(3, 7)) if effs else
                "<p>None: the approximate model explains the training data.</p>")
    diff = mjcf_diff(rep.get("approx_source"), effs)
    if diff:
        body.append("<h2>The MJCF change</h2>" + diff)
    elif effs:
        body.append("<h2>The MJCF change</h2><pre>" + "\n".join(esc(e.get("mjcf", "")) for e in effs) + "</pre>")
    wins = rep.get("mismatch", [])
    if wins:
        n_all = int(rep.get("n_mismatch_windows", len(wins)))
        body.append("<h2>Mismatch windows</h2><p class=muted>Where the approximate model's one-step residual is "
                    "beyond the noise, strongest first" + (f"; the {SHOWN_WINDOWS} strongest of {n_all}"
                                                          if n_all > SHOWN_WINDOWS else "") + ".</p>"
                    + pages.table(
            ["recording", "from [s]", "to [s]", "coordinate", "region"],
            [[esc(w.get("trajectory")), num(w.get("t_start")), num(w.get("t_end")), esc(w.get("coordinate")),
              esc(f"[{num(w['region'][0])}, {num(w['region'][1])}]" if w.get("region") else "")]
             for w in wins[:SHOWN_WINDOWS]]))
    un = rep.get("unexplained", [])
    if un:
        body.append("<h2>Left unexplained</h2><ul>" + "".join(
            f"<li>{esc(u.get('why') or str(u.get('n_windows', '')) + ' windows beyond noise')}</li>" for u in un)
            + "</ul>")
    ra = rep.get("residual_analysis", [])
    if ra:
        body.append("<h2>Residual analysis</h2>" + pages.table(
            ["coordinate", "Ljung-Box Q", "p", "predictable share"],
            [[esc(r.get("coordinate")), num(r.get("ljung_box_q")), num(r.get("p_value")),
              num(r.get("predictable_share"))] for r in ra]))
    rej = rep.get("rejected", [])
    if rej:
        body.append("<h2>Rejected</h2>" + pages.table(
            ["effect", "on", "why"], [[esc(r.get("effect")), esc(r.get("coordinate") or r.get("joint")),
                                       esc(r.get("why", ""))] for r in rej], wrap=(2,)))
    pngs = [os.path.join(out_dir, p) for p in rep.get("plots", []) if os.path.isfile(os.path.join(out_dir, p))]
    if pngs:
        body.append("<h2>Plots</h2>" + "".join(pages.image(p, os.path.basename(p)) for p in pngs))
    return pages.page(title, "".join(body))


def write(out_dir: str, rep: dict) -> str:
    return pages.write(os.path.join(out_dir, PAGE), html_of(out_dir, rep))
