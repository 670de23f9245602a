"""report.md: our tables, the plots and the paper's numbers (:mod:`slicecli.report.paper`) in
separate, labelled tables."""

from __future__ import annotations

import math

import numpy as np

from slicecli.report.metrics import CALIBRATION_COLUMNS, QUERY_COLUMNS, RANDOM_COLUMNS, VALIDATION_COLUMNS
from slicecli.report.paper import PAPER_ABLATION, PAPER_RANDOM, PAPER_RETRIEVED


def md_cell(v, digits=2):
    """A value as report.md prints it: NaN/inf and None as ``-``, floats with ``digits`` decimals."""
    if v is None:
        return "-"
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.{digits}f}"
    return str(v)


def md_table(rows, cols, headers=None) -> str:
    """A markdown table (no trailing newline) of ``rows``: dicts read in columns ``cols``, or
    lists/tuples in order; ``headers`` default to ``cols``."""
    headers = headers or cols
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    for r in rows:
        vals = r if isinstance(r, (list, tuple)) else [r.get(c) for c in cols]
        lines.append("| " + " | ".join(md_cell(v) for v in vals) + " |")
    return "\n".join(lines)


def report_md(conf, inputs, val, rand, accu, notes, meta, retmetrics, out_dir=None) -> str:
    """report.md's text: the rows of validation, random_validation and accuracy (lists of dicts)
    each beside the paper's table, the plots, then ``notes``; input paths relative to ``out_dir``."""
    import os

    def rel(p):  # relative to the report's folder: a moved or copied study still reads right
        return os.path.relpath(p, out_dir) if out_dir is not None else str(p)

    md = ["# slicecli report", ""]
    md.append(f"Inputs (paths relative to this report's folder): retrieval `{rel(inputs.retrieval)}`, "
              f"localization `{rel(inputs.loc)}`, truth `{rel(inputs.gt)}`"
              + (f", random references {', '.join(f'`{rel(p)}`' for p in inputs.random_loc)}"
                 if inputs.random_loc else "")
              + (f", accuracy run `{rel(inputs.accuracy_loc)}`" if inputs.accuracy_loc else "") + ".")
    if meta:
        s = meta.get("settings", {})
        md.append(f"Dataset `{meta.get('city')}` / `{meta.get('split')}`, estimator `{s.get('estimator')}`, "
                  f"n = {s.get('slices')} slices, {meta.get('meters_per_pixel')} m/px; tau = {conf.tau:g}.")
    if retmetrics:
        md.append("Retrieval: " + ", ".join(f"{k} {retmetrics[k]:.2f}"
                                            for k in ("R@1", "R@5", "R@10", "R@1%", "hit_rate")
                                            if isinstance(retmetrics.get(k), (int, float))) + " (%).")
    md += ["", "## Retrieved-reference validation (ours)", "",
           "Positive = the selected reference is the query's positive tile. Rates in %; `-` = undefined (0/0). "
           "Avg (m): estimated camera's error for Slice-Loc rows, tile-centre distance for Retrieval/GPS. "
           "SR@1, LS@10m, LS@5m, LS@1m: % of all queries (those without a retrieved tile or candidate count as "
           "misses) whose selected reference is the positive tile (accepted or not) / that are accepted with an "
           "error below 10 / 5 / 1 m (world position, whatever tile: a localized semi-positive counts; "
           "Retrieval/GPS: the tile centre). oracle@K: the positive is in the top K; oracle-loc@K: some top-K "
           "candidate is localized within 10 / 5 / 1 m, accepted or not. ECE, Brier (posterior rows): how well "
           "the selections' posteriors give their chance of being right (10-bin expected calibration error; "
           "mean squared error; 0 is perfect). ECE_chance: the median ECE a calibrated posterior shows on the "
           "same selections by chance (their outcomes drawn from the posteriors), ECE_p: the share of such "
           "draws at least as far off as the row (small: miscalibrated beyond chance)."
           + (f" +quarter rows: validated iff accepted and the estimate lies in the tile's central quarter "
              f"widened by {conf.quarter_margin_m:g} m (the square that holds a positive's camera, SPEC 5.1; "
              "an estimate outside it names a semi-positive or a wrong tile)." if conf.quarter_margin_m is not None
              else ""), "",
           md_table(val, VALIDATION_COLUMNS, ["method", "TP", "FP", "TN", "FN", "PoTN", "RoTN", "F1", "Acc", "R@1",
                                               "Avg (m)", *QUERY_COLUMNS, *CALIBRATION_COLUMNS]), "",
           "### Paper (VIGOR Chicago, Sample4Geo top-1) — not our results", "",
           md_table(PAPER_RETRIEVED, None, ["method", "TP", "FP", "TN", "FN", "PoTN", "RoTN", "Acc", "R@1",
                                            "Avg (m)"]), ""]
    md += ["## Random-reference validation (ours)", ""]
    if rand:
        md += [md_table([[r["split"], *r["_counts"], r["PoTN"], r["RoTN"], r["F1"], r["Acc"]] for r in rand], None,
                         ["split", "TP", "FP", "TN", "FN", "PoTN", "RoTN", "F1", "Acc"]), ""]
    else:
        md += ["Not run (give `--random-loc LOC.csv` from `make-pairs --mode random` -> `localize --pairs`).", ""]
    md += ["### Paper (DReSS same-area, random references) — not our results", "",
           md_table(PAPER_RANDOM, None, RANDOM_COLUMNS), ""]
    md += ["## Localization accuracy on the positive references (ours)", "",
           "Errors over the kept results; PoS = kept / all (%); shares in %; RoTN: negative = error > 10 m.", "",
           md_table(accu, ["method", "filtered", "count", "PoS", "loc_mean_m", "loc_median_m", "share_gt10m",
                            "ori_mean_deg", "ori_median_deg", "loc_lt1m", "loc_lt5m", "loc_lt10m", "ori_lt5deg",
                            "RoTN"],
                     ["method", "filtered", "count", "PoS", "loc mean (m)", "loc median (m)", ">10 m (%)",
                      "ori mean (deg)", "ori median (deg)", "<1 m", "<5 m", "<10 m", "<5 deg", "RoTN"]), "",
           "### Paper (DReSS same-area test, 45 deg noise, ablation table) — not our results", "",
           md_table(PAPER_ABLATION, None, ["stage", "loc mean (m)", "loc median (m)", ">10 m (%)", "ori mean (deg)",
                                           "ori median (deg)", ">10 deg (%)", "PoR (%)"]), ""]
    md += ["## Plots", "", "![lg NFA vs localization error](nfa_vs_error.png)", "",
           "![theta histogram](theta_hist.png)", "", "![recall@k](recall.png)", "",
           "![precision against accepted share](precision_share.png)", ""]
    if any(r.get("_reliability") for r in val):
        md += ["![reliability of the re-ranked posterior](reliability.png)", ""]
    if notes:
        md += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    return "\n".join(md)
