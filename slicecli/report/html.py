"""The HTML report: one self-contained folder (``html/`` in the report directory) that opens
with a double-click, no network: ``index.html`` (CSS and JavaScript inline) with the report's
tables (sortable by a click on a header), its plots and the failure gallery
(:mod:`slicecli.report.gallery`) with filters and sorting in plain JavaScript; ``tables/`` and
``plots/`` (copies of the report's CSVs and PNGs) and ``figures/`` (one ``slicecli show`` figure
per gallery pair) beside it.

Safety: every string that comes from an input (ids, file names, CSV cells, notes) goes through
:func:`html.escape` (text and double-quoted attributes); data for the script is JSON in a
``<script type="application/json">`` with ``<``, ``>`` and ``&`` escaped (:func:`script_json`);
the script only writes text (``textContent``), never markup; every link is a relative path to a
file inside the folder; a Content-Security-Policy allows only this page's own script and style
(by hash) and images from the folder, so even an injected handler would not run.
"""

from __future__ import annotations

import base64
import csv
import hashlib
import html
import io
import json
import math
import os
import time
from pathlib import Path

from slicecli.report.gallery import CATEGORIES, choose, draw_figures, figure_name, show_pairs

HTML_DIR = "html"  # the folder in the report directory
PAGE = "index.html"


def esc(v) -> str:
    """Text or a double-quoted attribute value: ``&``, ``<``, ``>``, ``"`` and ``'`` escaped."""
    return html.escape(str(v), quote=True)


def script_json(obj) -> str:
    """JSON that is safe inside a ``<script>`` element: ``<``, ``>`` and ``&`` as ``\\u003c``,
    ``\\u003e``, ``\\u0026`` (no ``</script>`` or ``<!--`` can end or bend the element)."""
    s = json.dumps(obj, ensure_ascii=False, allow_nan=False)
    return s.replace("&", "\\u0026").replace("<", "\\u003c").replace(">", "\\u003e")


def cell_text(raw: str) -> str:
    """A CSV cell as the page shows it (report.md's style): empty -> ``-``, integers as they
    are, other numbers with 2 decimals, anything else unchanged."""
    from slicecli.report.markdown import md_cell

    if raw == "":
        return "-"
    try:
        return str(int(raw))
    except ValueError:
        pass
    try:
        return md_cell(float(raw))
    except ValueError:
        return raw


def table_html(name: str, text: str) -> str:
    """A ``<table class="sortable">`` of CSV ``text`` (file ``name``): each cell shows
    :func:`cell_text` and keeps the CSV's exact text in ``data-v`` (and its tooltip)."""
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        return f'<p class="empty">{esc(name)} is empty.</p>'
    head, body = rows[0], rows[1:]
    out = [f'<table class="sortable" data-file="{esc(name)}"><thead><tr>']
    out += [f'<th scope="col" data-col="{i}" title="sort by {esc(h)}">{esc(h)}</th>' for i, h in enumerate(head)]
    out.append("</tr></thead><tbody>")
    for r in body:
        out.append("<tr>" + "".join(f'<td data-v="{esc(v)}" title="{esc(v)}">{esc(cell_text(v))}</td>' for v in r)
                   + "</tr>")
    out.append("</tbody></table>")
    return "".join(out)


def _num(v) -> str:
    """A number for a ``data-`` attribute (JavaScript's parseFloat reads it back); '' for none."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return ""
    return "" if math.isnan(f) else repr(f)


def _fmt(v, digits=2, unit="") -> str:
    """A number as a card shows it: ``digits`` decimals and ``unit``; NaN or none ``-``."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return "-"
    if math.isnan(f):
        return "-"
    return f"{f:.{digits}f}{unit}" if math.isfinite(f) else ("inf" if f > 0 else "-inf")


def card_html(i: int, card, row, n_slices, figure, why) -> str:
    """One gallery card (an ``<article class="card">``): ``card`` a row of
    :func:`slicecli.report.gallery.choose` (its verdict: ``accepted``), ``row`` its pair's LOC.csv
    row (strings), ``figure`` its figure's file name under ``figures/`` (None: ``why`` says why
    there is none)."""
    label = CATEGORIES[card["category"]][0]
    lg = float(card["lg_nfa"])
    accepted = bool(card["accepted"])
    right = bool(card["right"])

    def get(c):
        return row[c] if row is not None and c in row.index else ""

    attrs = {"category": card["category"], "order": str(i), "accepted": "true" if accepted else "false",
             "right": "true" if right else "false", "lg-nfa": _num(lg), "loc-err": _num(card["loc_err_m"]),
             "ori-err": _num(get("ori_err_deg")), "rank": _num(card["rank"]), "score": _num(get("retrieval_score")),
             "inliers": _num(get("n_inliers")), "query": card["query_id"], "ref": card["ref_id"]}
    out = ['<article class="card" ' + " ".join(f'data-{k}="{esc(v)}"' for k, v in attrs.items()) + ">"]
    out.append(f'<p class="cat cat-{esc(card["category"])}">{esc(label)}</p>')
    if figure:
        src = f"figures/{figure}"
        out.append(f'<a href="{esc(src)}"><img src="{esc(src)}" loading="lazy" alt="show figure of query '
                   f'{esc(card["query_id"])} and tile {esc(card["ref_id"])}"></a>')
    else:
        out.append(f'<p class="nofig">no figure: {esc(why)}</p>')
    n = f"/{n_slices}" if n_slices else ""
    items = [("query", card["query_id"]), ("tile", card["ref_id"]),
             ("rank", _fmt(card["rank"], 0)), ("retrieval score", _fmt(get("retrieval_score"), 3)),
             ("lg NFA", _fmt(lg)), ("inliers", _fmt(get("n_inliers"), 0) + n),
             ("loc error", _fmt(card["loc_err_m"], 1, " m")), ("heading error", _fmt(get("ori_err_deg"), 1, " deg")),
             ("verdict", ("accepted" if accepted else "rejected") + ", " + ("right" if right else "wrong") + " tile")]
    if card["from_ref"]:
        items.append(("replaced", f"rank {_fmt(card['from_rank'], 0)} tile {card['from_ref']} "
                                  f"(lg NFA {_fmt(card['from_lg_nfa'])})"))
    out.append("<dl>" + "".join(f'<dt>{esc(k)}</dt><dd class="f-{esc(k.replace(" ", "-"))}">{esc(v)}</dd>'
                                for k, v in items) + "</dl></article>")
    return "".join(out)


def write_html(conf, inputs, d, files: dict, notes, hdir) -> dict:
    """Write the page and its files into the folder ``hdir`` (empty; the caller swaps it into
    place): ``files`` the report's outputs {name: bytes} (every ``.csv`` becomes a table, every
    ``.png`` a plot), ``d`` the report's :class:`~slicecli.report.inputs.ReportData`. Returns
    {cards, figures, seconds (figure drawing), bytes (the folder)}."""
    hdir = Path(hdir)
    (hdir / "tables").mkdir(parents=True, exist_ok=True)
    (hdir / "plots").mkdir(exist_ok=True)
    tables, plots = [], []
    for name, data in files.items():
        if name.endswith(".csv"):
            (hdir / "tables" / name).write_bytes(data)
            tables.append((name, data.decode("utf-8")))
        elif name.endswith(".png"):
            (hdir / "plots" / name).write_bytes(data)
            plots.append(name)
    cards, totals = choose(d.loc, conf.tau, conf.gallery_max, picks=d.rerank,
                           nfa=d.nfa_selection(conf.tau) if d.rerank is None else None)
    pairs = show_pairs(inputs.loc, cards) if len(cards) else {}
    jobs = {}
    for (q, r), (_, sp) in pairs.items():
        if not isinstance(sp, str):
            jobs[figure_name(q, r)] = sp
    t0 = time.perf_counter()
    drawn = draw_figures(conf.execution, d.meta or {}, list(jobs.items()), hdir / "figures") if jobs else {}
    seconds = time.perf_counter() - t0
    n_slices = ((d.meta or {}).get("settings") or {}).get("slices")
    html_cards = []
    for i, card in cards.iterrows():
        k = (card["query_id"], card["ref_id"])
        row, sp = pairs.get(k, (None, f"pair not in {Path(inputs.loc).name}"))
        name = figure_name(*k)
        why = sp if isinstance(sp, str) else drawn.get(name, "not drawn")
        html_cards.append(card_html(i, card, row, n_slices, name if why is None else None, why))
    data = {"tau": conf.tau, "cap": conf.gallery_max, "cards": len(cards),
            "categories": [{"key": k, "label": lab, "description": desc, "shown": int((cards["category"] == k).sum()),
                            "total": totals[k]} for k, (lab, desc) in CATEGORIES.items()]}
    page = render_page(conf, inputs, d.meta or {}, tables, plots, html_cards, data, notes, hdir)
    (hdir / PAGE).write_text(page, encoding="utf-8")
    size = sum(p.stat().st_size for p in hdir.rglob("*") if p.is_file())
    return {"cards": len(cards), "figures": sum(v is None for v in drawn.values()), "seconds": seconds,
            "bytes": size}


def _csp(script: str, style: str) -> str:
    def h(s):
        return "'sha256-" + base64.b64encode(hashlib.sha256(s.encode("utf-8")).digest()).decode() + "'"

    return (f"default-src 'none'; script-src {h(script)}; style-src {h(style)}; img-src 'self' file:; "
            "base-uri 'none'; form-action 'none'")


def render_page(conf, inputs, meta, tables, plots, cards, data, notes, hdir) -> str:
    """index.html's text (see :func:`write_html`); input paths shown relative to ``hdir``, as text."""
    def rel(p):
        return os.path.relpath(Path(p).resolve(), Path(hdir).resolve())

    ins = [("retrieval", inputs.retrieval), ("localization", inputs.loc), ("truth", inputs.gt)]
    ins += [("random references", p) for p in inputs.random_loc]
    if inputs.accuracy_loc:
        ins.append(("accuracy run", inputs.accuracy_loc))
    s = meta.get("settings") or {}
    title = "slicecli report" + (f" - {meta.get('city')} / {meta.get('split')}" if meta.get("city") else "")
    sec = [f"<header><h1>{esc(title)}</h1><ul class='inputs'>"
           + "".join(f"<li>{esc(k)}: <code>{esc(rel(p))}</code></li>" for k, p in ins) + "</ul>"]
    if meta:
        sec.append(f"<p>estimator <code>{esc(s.get('estimator'))}</code>, n = {esc(s.get('slices'))} slices, "
                   f"{esc(meta.get('meters_per_pixel'))} m/px; accepted iff lg NFA &lt; tau = {esc(f'{conf.tau:g}')}"
                   "</p>")
    sec.append('<nav><a href="#tables">tables</a> <a href="#plots">plots</a> <a href="#gallery">gallery</a></nav>'
               "</header><main>")
    sec.append('<section id="tables"><h2>Tables</h2><p class="hint">Click a column header to sort.</p>')
    for name, text in tables:
        sec.append(f'<h3>{esc(name)} <a class="raw" href="tables/{esc(name)}">csv</a></h3>'
                   f'<div class="scroll">{table_html(name, text)}</div>')
    sec.append('</section><section id="plots"><h2>Plots</h2>')
    sec += [f'<figure><img src="plots/{esc(n)}" alt="{esc(n)}"><figcaption>{esc(n)}</figcaption></figure>'
            for n in plots]
    sec.append('</section><section id="gallery"><h2>Gallery</h2><ul class="cats">')
    sec += [f"<li><b>{esc(c['label'])}</b>: {esc(c['description'])} ({c['shown']} shown of {c['total']})</li>"
            for c in data["categories"]]
    sec.append(f"</ul><p class='hint'>At most {esc(conf.gallery_max)} cards per category; a pair in several "
               "categories has a card in each.</p>")
    opts = "".join(f'<option value="{esc(c["key"])}">{esc(c["label"])} ({c["shown"]})</option>'
                   for c in data["categories"])
    sec.append(CONTROLS.format(categories=opts))
    sec.append('<div id="cards">' + "".join(cards) + "</div></section>")
    if notes:
        sec.append('<section id="notes"><h2>Notes</h2><ul>' + "".join(f"<li>{esc(n)}</li>" for n in notes)
                   + "</ul></section>")
    sec.append("</main>")
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta http-equiv="Content-Security-Policy" content="{esc(_csp(SCRIPT, STYLE))}">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1"><title>{esc(title)}</title>'
            f"<style>{STYLE}</style></head><body>{''.join(sec)}"
            f'<script type="application/json" id="report-data">{script_json(data)}</script>'
            f"<script>{SCRIPT}</script></body></html>\n")


CONTROLS = """<div id="controls">
<label>category <select id="f-category"><option value="">all</option>{categories}</select></label>
<label>verdict <select id="f-accepted"><option value="">any</option><option value="true">accepted</option>
<option value="false">rejected</option></select></label>
<label>loc error from <input id="f-err-min" type="number" step="any" min="0" size="6"> to
<input id="f-err-max" type="number" step="any" min="0" size="6"> m</label>
<label>sort by <select id="sort-key"><option value="order">category order</option><option value="lgNfa">lg NFA</option>
<option value="locErr">loc error</option><option value="oriErr">heading error</option><option value="rank">rank</option>
<option value="score">retrieval score</option><option value="inliers">inliers</option></select></label>
<select id="sort-dir" aria-label="sort direction"><option value="asc">ascending</option>
<option value="desc">descending</option></select>
<output id="shown"></output></div>"""

STYLE = """
body{font:14px/1.4 system-ui,sans-serif;margin:0 1.5em 2em;color:#222}
h1{font-size:1.5em}h2{border-bottom:1px solid #ccc;margin-top:1.5em}h3{font-size:1.05em}
code{background:#f3f3f3;padding:0 .2em}nav a{margin-right:1em}.hint{color:#666}
table.sortable{border-collapse:collapse;margin-bottom:1em}
table.sortable th,table.sortable td{border:1px solid #ddd;padding:2px 6px;text-align:right}
table.sortable th{background:#f0f0f0;cursor:pointer;user-select:none}
table.sortable th[aria-sort=ascending]::after{content:" \\25B2"}
table.sortable th[aria-sort=descending]::after{content:" \\25BC"}
table.sortable td:first-child{text-align:left}
figure{display:inline-block;margin:0 1em 1em 0}figure img{max-width:100%;border:1px solid #ddd}
#controls{position:sticky;top:0;background:#fff;padding:.5em 0;border-bottom:1px solid #ddd;z-index:1}
#controls label{margin-right:1em}#controls input{width:6em}.scroll{overflow-x:auto}
#cards{display:grid;grid-template-columns:repeat(auto-fill,minmax(330px,1fr));gap:12px;margin-top:12px}
.card{border:1px solid #ccc;border-radius:4px;padding:6px;overflow-wrap:anywhere}
.card[hidden]{display:none}.card img{width:100%;height:auto;display:block}
.card dl{display:grid;grid-template-columns:auto 1fr;gap:0 .6em;margin:.4em 0 0}.card dt{color:#666}
.card dd{margin:0}.cat{margin:0 0 4px;font-weight:bold}.nofig{color:#a00;min-height:3em}
.cat-false_positive{color:#b00}.cat-false_negative{color:#a60}.cat-largest_error{color:#606}
.cat-rerank_right_to_wrong{color:#b00}.cat-rerank_wrong_to_right{color:#070}.cat-rerank_wrong_to_wrong{color:#555}
"""

SCRIPT = """
(function () {
  "use strict";
  function num(s) { var v = parseFloat(s); return isNaN(v) ? null : v; }
  function cmp(a, b) {  // numbers before text, missing values last
    var x = num(a), y = num(b);
    if (x !== null && y !== null) { return x - y; }
    if (x !== null) { return -1; }
    if (y !== null) { return 1; }
    return String(a).localeCompare(String(b));
  }
  document.querySelectorAll("table.sortable").forEach(function (table) {
    var heads = table.querySelectorAll("th");
    heads.forEach(function (th, col) {
      th.addEventListener("click", function () {
        var dir = th.getAttribute("aria-sort") === "ascending" ? "descending" : "ascending";
        heads.forEach(function (h) { h.removeAttribute("aria-sort"); });
        th.setAttribute("aria-sort", dir);
        var body = table.tBodies[0], rows = Array.prototype.slice.call(body.rows);
        rows.sort(function (r, s) {
          var a = r.cells[col].getAttribute("data-v"), b = s.cells[col].getAttribute("data-v");
          var c = cmp(a, b);
          return dir === "ascending" ? c : -c;
        });
        rows.forEach(function (r) { body.appendChild(r); });
      });
    });
  });
  var data = JSON.parse(document.getElementById("report-data").textContent);
  var box = document.getElementById("cards");
  if (!box) { return; }
  var cards = Array.prototype.slice.call(box.querySelectorAll(".card"));
  var el = function (id) { return document.getElementById(id); };
  function apply() {
    var cat = el("f-category").value, acc = el("f-accepted").value;
    var lo = num(el("f-err-min").value), hi = num(el("f-err-max").value);
    var key = el("sort-key").value, desc = el("sort-dir").value === "desc", shown = 0;
    cards.forEach(function (c) {
      var e = num(c.dataset.locErr);
      var ok = (!cat || c.dataset.category === cat) && (!acc || c.dataset.accepted === acc) &&
               (lo === null || (e !== null && e >= lo)) && (hi === null || (e !== null && e <= hi));
      c.hidden = !ok;
      if (ok) { shown += 1; }
    });
    var order = cards.slice().sort(function (a, b) {
      var x = num(a.dataset[key]), y = num(b.dataset[key]);
      if (x === null || y === null) {
        if (x === null && y === null) { return num(a.dataset.order) - num(b.dataset.order); }
        return x === null ? 1 : -1;  // missing values last in either direction
      }
      return (desc ? y - x : x - y) || num(a.dataset.order) - num(b.dataset.order);
    });
    order.forEach(function (c) { box.appendChild(c); });
    var cut = data.categories.filter(function (c) { return c.total > c.shown; })
      .map(function (c) { return c.label + " " + c.shown + " of " + c.total; });
    el("shown").textContent = shown + " of " + cards.length + " cards shown" +
      (cut.length ? " (capped at " + data.cap + ": " + cut.join(", ") + ")" : "");
  }
  ["f-category", "f-accepted", "f-err-min", "f-err-max", "sort-key", "sort-dir"].forEach(function (id) {
    el(id).addEventListener("input", apply);
    el(id).addEventListener("change", apply);
  });
  apply();
}());
"""
