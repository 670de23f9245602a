"""Stage: report -- :func:`main` ``(conf, inputs, out_dir) -> out_dir`` (what it writes: the
package docstring of :mod:`slicecli.report`)."""

from __future__ import annotations

import json
from pathlib import Path

from slicecli.errors import SlicecliError
from slicecli.report.conf import ReportConf, ReportInputs
from slicecli.report.inputs import load_inputs
from slicecli.report.markdown import report_md
from slicecli.report.metrics import ACCURACY_COLUMNS, RANDOM_COLUMNS, SELECTION_COLUMNS, VALIDATION_COLUMNS
from slicecli.report.plots import plot_nfa_vs_error, plot_precision_share, plot_recall, plot_reliability, plot_theta_hist
from slicecli.report.studies import accuracy, random_validation, validation
from slicecli.report.tables import csv_text, sidecar, slice_thetas

OUTPUTS = ("validation.csv", "random_validation.csv", "accuracy.csv", "nfa_vs_error.png", "theta_hist.png",
           "recall.png", "precision_share.png", "reliability.png", "posterior_selections.csv", "report.md")


def main(conf: ReportConf, inputs: ReportInputs, out_dir) -> Path:
    """Compute everything in memory, then write all outputs of ``out_dir`` in one atomic group."""
    from slicecli.atomic import atomic_group

    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise SlicecliError("report output exists and is not a directory", path=out_dir)
    d = load_inputs(inputs)
    notes = list(d.notes)
    val, n1 = validation(conf, d)
    rand = random_validation(conf, inputs.random_loc)
    accu, pop, n2 = accuracy(conf, d, inputs)
    notes += n1 + n2
    thetas = slice_thetas(sidecar(inputs.loc, ".slices"), d.loc)
    retm_p = sidecar(inputs.retrieval, ".metrics.json")
    retm = {}
    if retm_p.exists():
        try:
            retm = json.loads(retm_p.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            notes.append(f"{retm_p.name} unreadable: retrieval metrics not shown.")
    png_nfa = plot_nfa_vs_error(d.loc, pop, conf)
    png_theta, n3 = plot_theta_hist(thetas, d.meta)
    if n3:
        notes.append(n3)
    png_rec = plot_recall(d.retq, retm.get("tiles"))
    png_prec = plot_precision_share(val)
    md = report_md(conf, inputs, val, rand, accu, notes, d.meta, retm, out_dir)
    files = {"validation.csv": csv_text(val, VALIDATION_COLUMNS).encode(),
             "accuracy.csv": csv_text(accu, ACCURACY_COLUMNS).encode(),
             "nfa_vs_error.png": png_nfa, "theta_hist.png": png_theta, "recall.png": png_rec,
             "precision_share.png": png_prec, "report.md": md.encode("utf-8")}
    if any(r.get("_reliability") for r in val):  # a re-ranked posterior row: how well its values keep their word
        files["reliability.png"] = plot_reliability(val)
        files["posterior_selections.csv"] = csv_text(selection_rows(val), SELECTION_COLUMNS).encode()
    if rand:
        files["random_validation.csv"] = csv_text(rand, RANDOM_COLUMNS).encode()
    out_dir.mkdir(parents=True, exist_ok=True)
    names = list(files)
    # the html folder is drawn first and swapped in with the files: a failure leaves neither
    with _html_dir(conf, out_dir) as hdir:
        if hdir is not None:
            from slicecli.report.html import write_html

            write_html(conf, inputs, d, files, notes, hdir)
        with atomic_group([out_dir / n for n in names]) as tmps:
            for n, t in zip(names, tmps):
                Path(t).write_bytes(files[n])
    # an optional output this report has not (no posterior row, no random run) must not survive
    # from an earlier report in this folder: pooling a stale posterior_selections.csv would mix runs
    for n in OUTPUTS:
        if n not in files:
            (out_dir / n).unlink(missing_ok=True)
    return out_dir


def selection_rows(val) -> list:
    """posterior_selections.csv's rows: for each validation row with ``"_selections"`` (the
    posterior rows), one dict per query in the row's order (``right``, ``accepted``: 0 / 1)."""
    out = []
    for r in val:
        s = r.get("_selections")
        if not s:
            continue
        for q, ref, p, ok, acc in zip(s["query_id"], s["ref_id"], s["posterior"], s["right"], s["accepted"]):
            out.append({"method": r["method"], "query_id": q, "ref_id": ref, "posterior": float(p),
                        "right": int(bool(ok)), "accepted": int(bool(acc))})
    return out


def _html_dir(conf: ReportConf, out_dir: Path):
    """A temporary folder that replaces ``out_dir/html`` on success (``conf.html``), else None."""
    import contextlib

    from slicecli.atomic import atomic_dir
    from slicecli.report.html import HTML_DIR

    return atomic_dir(out_dir / HTML_DIR) if conf.html else contextlib.nullcontext()
