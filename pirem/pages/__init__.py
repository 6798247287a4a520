"""HTML pages of runs, diagnoses and grids: one self-contained file each (styles inline, plots
embedded as data URIs, a video linked beside it), readable on a phone, no network.

Every page carries the figures it shows as ``data-field`` attributes, so a test can compare a
page with the files it was made from, and a small script that, once the page has loaded, marks
``<html data-check="ok">`` when every image decoded and every video's metadata loaded (else
``"broken: WHAT"``) and records ``data-load-ms`` (``tests/test_pages.py`` reads both in headless
Chromium).
"""
from __future__ import annotations

import base64
import html
import os
import tempfile

CSS = """
body{font:15px/1.45 system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;color:#1d2330;background:#f6f7f9}
main{max-width:980px;margin:0 auto;padding:12px 16px 40px}
h1{font-size:1.35em;margin:.6em 0 .2em}h2{font-size:1.1em;margin:1.6em 0 .4em;border-bottom:1px solid #d8dce3}
.muted{color:#5d6677}.ok{color:#17803d;font-weight:600}.bad{color:#b3261e;font-weight:600}
.cards{display:flex;flex-wrap:wrap;gap:8px;margin:.6em 0}
.card{background:#fff;border:1px solid #d8dce3;border-radius:8px;padding:6px 12px;min-width:110px}
.card b{display:block;font-size:1.2em}
.scroll{overflow-x:auto;-webkit-overflow-scrolling:touch}
table{border-collapse:collapse;background:#fff;font-size:.92em;min-width:100%}
th,td{border:1px solid #d8dce3;padding:4px 8px;text-align:left;vertical-align:top;white-space:nowrap}
th{background:#eef1f5}td.wrap{white-space:normal;min-width:16em}
img,video{max-width:100%;height:auto;background:#fff;border:1px solid #d8dce3;border-radius:6px}
pre{background:#fff;border:1px solid #d8dce3;padding:8px;overflow-x:auto;font-size:.85em}
.add{color:#17803d}.del{color:#b3261e}
"""

CHECK_JS = """
window.addEventListener('load', function () {
  var root = document.documentElement, bad = [];
  root.dataset.loadMs = String(Math.round(performance.now()));
  Array.prototype.forEach.call(document.images, function (im) {
    if (!im.complete || !im.naturalWidth) bad.push('image ' + (im.alt || im.src.slice(0, 40)));
  });
  var videos = document.getElementsByTagName('video'), waiting = videos.length;
  function done() { root.dataset.check = bad.length ? 'broken: ' + bad.join('; ') : 'ok'; }
  if (!waiting) return done();
  Array.prototype.forEach.call(videos, function (v) {
    function one(ok) { if (!ok) bad.push('video ' + v.getAttribute('src')); if (--waiting === 0) done(); }
    if (v.readyState >= 1) return one(true);
    v.addEventListener('loadedmetadata', function () { one(true); });
    v.addEventListener('error', function () { one(false); });
  });
});
"""


def esc(x) -> str:
    return html.escape(str(x), quote=True)


def num(v, digits: int = 3) -> str:
    """A number as a page shows it (``–`` for None)."""
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    try:
        return f"{float(v):.{digits}g}"
    except (TypeError, ValueError):
        return esc(v)


def effect_params(e: dict) -> str:
    """``stiffness 24.7 N/m [23.1, 28.1]; ...``: an effect's parameters with units and intervals."""
    units, ci = e.get("units", {}), e.get("interval_95", {})
    out = []
    for k, v in e.get("params", {}).items():
        lo_hi = ci.get(k)
        pair = isinstance(lo_hi, (list, tuple)) and len(lo_hi) == 2
        interval = f" [{num(lo_hi[0])}, {num(lo_hi[1])}]" if pair else ""
        out.append(f"{esc(k)} {num(v)} {esc(units.get(k, ''))}{interval}")
    return "; ".join(out)


def field(name: str, text: str, tag: str = "span") -> str:
    """``text`` (already HTML) marked as the page's figure ``name``."""
    return f'<{tag} data-field="{esc(name)}">{text}</{tag}>'


def cards(items) -> str:
    """[(label, html, field name or None)] as a row of cards."""
    out = []
    for label, value, name in items:
        v = field(name, value, "b") if name else f"<b>{value}</b>"
        out.append(f'<div class="card"><span class="muted">{esc(label)}</span>{v}</div>')
    return '<div class="cards">' + "".join(out) + "</div>"


def table(headers, rows, wrap=()) -> str:
    """A table; each row a list of HTML cells; columns in ``wrap`` may break lines."""
    head = "".join(f"<th>{esc(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f'<td{" class=wrap" if i in wrap else ""}>{c}</td>' for i, c in enumerate(r))
                   + "</tr>" for r in rows)
    return f'<div class="scroll"><table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>'


def image(path: str, alt: str) -> str:
    """A PNG embedded as a data URI (the page needs no file beside it)."""
    with open(path, "rb") as f:
        data = base64.b64encode(f.read()).decode()
    return f'<p><img alt="{esc(alt)}" src="data:image/png;base64,{data}"></p>'


def video(src_rel: str) -> str:
    return f'<p><video controls preload="metadata" src="{esc(src_rel)}"></video></p>'


def page(title: str, body: str) -> str:
    return ("<!doctype html><html lang=en><head><meta charset=utf-8>"
            '<meta name=viewport content="width=device-width,initial-scale=1">'
            f"<title>{esc(title)}</title><style>{CSS}</style></head><body><main>{body}</main>"
            f"<script>{CHECK_JS}</script></body></html>")


def write(path: str, text: str) -> str:
    """The page written atomically (a temporary file renamed over it); returns its path."""
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".page-", suffix=".html", dir=d)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path
