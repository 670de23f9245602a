"""The evidence a slice-pose estimator gives the NFA, from the LOC.csv of a top-K run
(``slicecli localize --retrieval RET.csv --topk K``), as issue 20 measures it:

* positives accepted: share of the candidates that are the query's positive tile with lg NFA < tau;
* wrong tiles accepted: share of the candidates whose tile does not contain the camera
  (``gt_x, gt_y`` outside ``[0, S)``) with lg NFA < tau;
* top-1 validation (rank-1 candidate of each query, no GPS; SPEC 6 reference validation, the
  report's ``confusion``): TP (positive, accepted), FP (not positive, accepted), TN, FN;
  ``top1_RoTN`` = TN / (TN + FP), where a correctly localized semi-positive at rank 1 counts as FP;
  retrieval R@1 = share of queries whose rank 1 is the positive; validated R@1 = TP / (TP + FP);
  the lift = validated - retrieval R@1 (points); after filtering (accepted rank-1 candidates):
  median world error (m) and share > 10 m;
* localization (SPEC 6 failure detection, the report's ``accuracy_row``: a localization with an
  error > 10 m is a negative): ``loc_RoTN`` and the filtered median / share > 10 m over the
  report's accuracy population (the pairs whose tile is the positive, as ``slicecli report``'s
  accuracy.csv), and ``loc_RoTN_all`` over every candidate localization of the run;
* with ``quarter`` (``(margin m, m/px)``): the report's ``Slice-Loc+quarter`` decision (accepted and
  the estimate in the tile's central quarter widened by the margin, ``slicecli.report.studies.
  in_positive_square``): ``top1_TPR_quarter``, ``top1_RoTN_quarter`` and the filtered
  ``median_err_m_quarter`` / ``share_gt10m_quarter``.

With ``--poses`` (the run's LOC.poses.csv) it adds per-slice errors over the slices of the
positive pairs, in the columns of the paper's supervision table: the slice scene point's error
against the depth scene point (m: mean, median, < 5 m) and the slice heading's error (deg: mean,
median, < 5 deg). The bev family's scene point is its footprint centroid, not the depth point
(~8 m apart by construction), so for bev and bev-net only the heading columns measure accuracy;
``benchmarks/slice_supervision.py`` gives bev-net's per-slice localization.

    python benchmarks/nfa_evidence.py LOC.csv --tile-size 640 [--name bev] [--json out.json] [--queries N]
        [--poses LOC.poses.csv]

``--queries N``: only the first N queries of the file (in their order of appearance), to compare
a longer run with a shorter one of the same settings on the same queries.
"""

from __future__ import annotations

import argparse
import csv
import json

import numpy as np

from slicecli.report.metrics import NEGATIVE_M, accuracy_row, confusion


def evidence(rows, S: int, tau: float = 0.0, quarter=None) -> dict:
    """The metrics above from LOC.csv rows (dicts of strings); percentages and metres.
    ``quarter``: ``(margin_m, meters_per_pixel)`` adds the +quarter columns (VIGOR layout)."""
    acc = np.array([float(r["lg_nfa"]) < tau for r in rows])
    pos = np.array([r["positive"] == "true" for r in rows])
    gx, gy = (np.array([float(r[k]) for r in rows]) for k in ("gt_x", "gt_y"))
    out_tile = ~((gx >= 0) & (gx < S) & (gy >= 0) & (gy < S))
    top = np.array([r["rank"] in ("1", "") for r in rows])
    err = np.array([float(r["loc_err_m"]) for r in rows])
    ori = np.array([float(r["ori_err_deg"]) for r in rows])
    c = confusion(pos[top], acc[top])
    queries = int(top.sum())
    e = err[top & acc]

    def pct(a, b):
        return float(100.0 * a / b) if b else float("nan")

    r1 = pct(int((top & pos).sum()), queries)
    loc = accuracy_row("Slice-Loc", True, err[pos], ori[pos], acc[pos])
    loc_all = accuracy_row("Slice-Loc", True, err, ori, acc)
    return {"pairs": len(rows), "queries": queries,
            "positives": int(pos.sum()), "positives_accepted": pct(int((pos & acc).sum()), int(pos.sum())),
            "wrong_tiles": int(out_tile.sum()), "wrong_accepted": pct(int((out_tile & acc).sum()), int(out_tile.sum())),
            **{k: c[k] for k in ("TP", "FP", "TN", "FN")}, "top1_RoTN": c["RoTN"], "retrieval_R1": r1,
            "validated_R1": c["R@1"], "lift": c["R@1"] - r1, "accepted_top1": int(e.size),
            "median_err_m": float(np.median(e)) if e.size else float("nan"),
            "share_gt10m": pct(int((e > NEGATIVE_M).sum()), int(e.size)),
            "loc_RoTN": loc["RoTN"], "loc_negatives": int((err[pos] > NEGATIVE_M).sum()),
            "loc_median_m": loc["loc_median_m"], "loc_share_gt10m": loc["share_gt10m"],
            "loc_RoTN_all": loc_all["RoTN"], "loc_negatives_all": int((err > NEGATIVE_M).sum()),
            **(quarter_columns(rows, top, pos, acc, err, S, *quarter) if quarter is not None else {})}


def quarter_columns(rows, top, pos, acc, err, S, margin_m, mpp) -> dict:
    """The top-1 validation of the report's ``Slice-Loc+quarter`` row (see the module doc)."""
    import pandas as pd

    from slicecli.report.studies import in_positive_square

    xy = pd.DataFrame({k: [float(r[k]) for r in rows] for k in ("x", "y")})
    inside, why = in_positive_square(xy, {"tile_size": S, "meters_per_pixel": mpp, "layout": "vigor"}, margin_m)
    aq = acc & inside
    c = confusion(pos[top], aq[top])
    e = err[top & aq]
    return {"top1_TPR_quarter": 100.0 * c["TP"] / (c["TP"] + c["FN"]) if c["TP"] + c["FN"] else float("nan"),
            "top1_RoTN_quarter": c["RoTN"], "FP_quarter": c["FP"],
            "median_err_m_quarter": float(np.median(e)) if e.size else float("nan"),
            "share_gt10m_quarter": float(100.0 * (e > NEGATIVE_M).sum() / e.size) if e.size else float("nan")}


def slice_table(rows, poses) -> dict:
    """The paper's supervision-table columns over the slices of the positive pairs: ``poses`` are
    LOC.poses.csv rows (dicts of strings; ``slice_err_m`` = scene-point error, m), ``rows`` the
    LOC.csv rows giving each pair's truth heading and whether its tile is the positive."""
    truth = {(r["query_id"], r["ref_id"]): float(r["gt_heading"]) for r in rows if r["positive"] == "true"}
    sel = [p for p in poses if (p["query_id"], p["ref_id"]) in truth]
    le = np.array([float(p["slice_err_m"]) for p in sel])
    d = np.abs(np.array([float(p["heading"]) - truth[p["query_id"], p["ref_id"]] for p in sel])) % 360.0
    oe = np.minimum(d, 360.0 - d)
    row = accuracy_row("slices", False, le, oe, np.ones(len(sel), bool))
    return {"slices": len(sel), "slice_loc_mean_m": row["loc_mean_m"], "slice_loc_median_m": row["loc_median_m"],
            "slice_loc_lt5m": row["loc_lt5m"], "slice_ori_mean_deg": row["ori_mean_deg"],
            "slice_ori_median_deg": row["ori_median_deg"], "slice_ori_lt5deg": row["ori_lt5deg"]}


def read_rows(path):
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("loc")
    ap.add_argument("--tile-size", type=int, required=True, help="tile side S (px) of the run's dataset")
    ap.add_argument("--tau", type=float, default=0.0)
    ap.add_argument("--name", default="")
    ap.add_argument("--json", default=None)
    ap.add_argument("--queries", type=int, default=None, help="only the first N queries of the file")
    ap.add_argument("--poses", default=None, help="the run's LOC.poses.csv: add the per-slice supervision table")
    a = ap.parse_args(argv)
    rows = read_rows(a.loc)
    if a.queries is not None:
        keep = set(list(dict.fromkeys(r["query_id"] for r in rows))[:a.queries])
        rows = [r for r in rows if r["query_id"] in keep]
    m = evidence(rows, a.tile_size, a.tau)
    if a.poses:
        m.update(slice_table(rows, read_rows(a.poses)))
    print(f"{a.name or a.loc}: " + ", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in m.items()))
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump({"name": a.name, "loc": a.loc, **m}, fh, indent=1)


if __name__ == "__main__":
    main()
