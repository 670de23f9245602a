"""The evidence a slice-pose estimator gives the NFA, from the LOC.csv of a top-K run
(``slicecli localize --retrieval RET.csv --topk K``), as issue 20 measures it:

* positives accepted: share of the candidates that are the query's positive tile with lg NFA < tau;
* wrong tiles accepted: share of the candidates whose tile does not contain the camera
  (``gt_x, gt_y`` outside ``[0, S)``) with lg NFA < tau;
* top-1 validation (rank-1 candidate of each query, no GPS): TP (positive, accepted), FP (not
  positive, accepted), TN (not positive, rejected), FN (positive, rejected); RoTN = TN / (TN + FP);
  retrieval R@1 = share of queries whose rank 1 is the positive; validated R@1 = TP / (TP + FP);
  the lift = validated - retrieval R@1 (points);
* after filtering (accepted rank-1 candidates): median world error (m) and share > 10 m.

    python benchmarks/nfa_evidence.py LOC.csv --tile-size 640 [--name bev] [--json out.json] [--queries N]

``--queries N``: only the first N queries of the file (in their order of appearance), to compare
a longer run with a shorter one of the same settings on the same queries.
"""

from __future__ import annotations

import argparse
import csv
import json

import numpy as np


def evidence(rows, S: int, tau: float = 0.0) -> dict:
    """The metrics above from LOC.csv rows (dicts of strings); percentages and metres."""
    acc = np.array([float(r["lg_nfa"]) < tau for r in rows])
    pos = np.array([r["positive"] == "true" for r in rows])
    gx, gy = (np.array([float(r[k]) for r in rows]) for k in ("gt_x", "gt_y"))
    out_tile = ~((gx >= 0) & (gx < S) & (gy >= 0) & (gy < S))
    top = np.array([r["rank"] in ("1", "") for r in rows])
    err = np.array([float(r["loc_err_m"]) for r in rows])
    tp, fp = int((top & pos & acc).sum()), int((top & ~pos & acc).sum())
    tn, fn = int((top & ~pos & ~acc).sum()), int((top & pos & ~acc).sum())
    queries = int(top.sum())
    e = err[top & acc]

    def pct(a, b):
        return float(100.0 * a / b) if b else float("nan")

    r1 = pct(int((top & pos).sum()), queries)
    v1 = pct(tp, tp + fp)
    return {"pairs": len(rows), "queries": queries,
            "positives": int(pos.sum()), "positives_accepted": pct(int((pos & acc).sum()), int(pos.sum())),
            "wrong_tiles": int(out_tile.sum()), "wrong_accepted": pct(int((out_tile & acc).sum()), int(out_tile.sum())),
            "TP": tp, "FP": fp, "TN": tn, "FN": fn, "RoTN": pct(tn, tn + fp), "retrieval_R1": r1, "validated_R1": v1,
            "lift": v1 - r1, "accepted_top1": int(e.size),
            "median_err_m": float(np.median(e)) if e.size else float("nan"),
            "share_gt10m": pct(int((e > 10).sum()), int(e.size))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("loc")
    ap.add_argument("--tile-size", type=int, required=True, help="tile side S (px) of the run's dataset")
    ap.add_argument("--tau", type=float, default=0.0)
    ap.add_argument("--name", default="")
    ap.add_argument("--json", default=None)
    ap.add_argument("--queries", type=int, default=None, help="only the first N queries of the file")
    a = ap.parse_args(argv)
    with open(a.loc, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if a.queries is not None:
        first = list(dict.fromkeys(r["query_id"] for r in rows))[:a.queries]
        keep = set(first)
        rows = [r for r in rows if r["query_id"] in keep]
    m = evidence(rows, a.tile_size, a.tau)
    print(f"{a.name or a.loc}: " + ", ".join(f"{k} {v:.1f}" if isinstance(v, float) else f"{k} {v}" for k, v in m.items()))
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump({"name": a.name, "loc": a.loc, **m}, fh, indent=1)


if __name__ == "__main__":
    main()
