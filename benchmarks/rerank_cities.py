"""The re-ranker on cities it was not calibrated on (issue 31): calibrate on several cities,
apply to fresh ones, with and without the GPS distance, and print the issue's table.

    .venv/bin/python benchmarks/rerank_cities.py --calib DIR1 DIR2 DIR3 --test DIR4 DIR5 [--k 5] [--out OUT]
        [--form listwise|logistic] [--without FEATURE ...]

Each DIR holds one city's run as benchmarks' helpers lay it out: ``ret{K}.csv`` (``slicecli
retrieve --topk K --gps-noise-m 30``), ``loc{K}.csv`` (``slicecli localize --retrieval ret{K}.csv
--topk K``, with its sidecars) and ``gt.csv`` (``slicecli inspect``). The calibration is
``slicecli calibrate --rerank`` over the calibration DIRs (folds by city), once with their RET.csv
(the GPS distance a feature) and once without; the test numbers are ``slicecli report
--rerank-model`` rows over each test DIR, the report's own functions. Prints one table (retrieval
rank 1, the two posterior rows, oracle@K per test city, then each posterior row over all test
cities pooled) and writes it as CSV; nothing here chooses anything.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

CLI = [sys.executable, "-m", "slicecli"]


def run(*args):
    res = subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True)
    if res.returncode:
        sys.exit(f"failed: slicecli {' '.join(map(str, args))}\n{res.stderr[-2000:]}")
    return res.stdout


def table(rep: Path):
    v = pd.read_csv(rep / "validation.csv").set_index("method")
    return v


def pooled(out: Path, tests, k: int) -> list:
    """One row per posterior row over all test cities' selections together (each report's
    posterior_selections.csv): with ~100 queries a city's ECE is mostly chance, the pooled one
    much less so (ECE_chance says how much)."""
    from slicecli.rerank.model import brier, ece, ece_chance

    sel = pd.concat([pd.read_csv(out / f"report-{d.name}-k{k}" / "posterior_selections.csv") for d in tests])
    rows = []
    for method, g in sel.groupby("method", sort=False):
        p, y, acc = g["posterior"].to_numpy(float), g["right"].to_numpy(bool), g["accepted"].to_numpy(bool)
        chance, pval = ece_chance(p, y)
        rows.append({"city": f"all {len(tests)}", "method": method, "SR@1": 100 * y.mean(),
                     "accepted %": 100 * acc.mean(), "precision": 100 * y[acc].mean() if acc.any() else np.nan,
                     "ECE": ece(p, y), "ECE_chance": chance, "ECE_p": pval, "Brier": brier(p, y)})
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calib", nargs="+", type=Path, required=True)
    ap.add_argument("--test", nargs="+", type=Path, required=True)
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--out", type=Path, default=Path("rerank_cities_out"))
    ap.add_argument("--delta", type=float, default=0.1)
    ap.add_argument("--form", choices=("listwise", "logistic"), default="listwise",
                    help="the posterior's form (calibrate --rerank --form)")
    ap.add_argument("--without", nargs="*", default=[], metavar="FEATURE",
                    help="features left out of both calibrations (calibrate --rerank --without): an ablation")
    a = ap.parse_args(argv)
    names = [d.name for d in a.test]
    if len(set(names)) < len(names):  # each test city's report folder and row are named by it
        sys.exit(f"test folders must have distinct names (got {' '.join(names)})")
    a.out.mkdir(parents=True, exist_ok=True)
    k = a.k
    locs = [x for d in a.calib for x in ("--loc", d / f"loc{k}.csv")]
    rets = [x for d in a.calib for x in ("--retrieval", d / f"ret{k}.csv")]
    gps, nogps = a.out / f"rerank-gps-k{k}.json", a.out / f"rerank-nogps-k{k}.json"
    without = [x for f in a.without for x in ("--without", f)]
    print(run("calibrate", "--rerank", *locs, *rets, "--delta", a.delta, "--form", a.form, *without, "--out", gps))
    print(run("calibrate", "--rerank", *locs, "--delta", a.delta, "--form", a.form, *without, "--out", nogps))
    rows = []
    for d in a.test:
        rep = a.out / f"report-{d.name}-k{k}"
        run("report", "--retrieval", d / f"ret{k}.csv", "--loc", d / f"loc{k}.csv", "--gt", d / "gt.csv",
            "--gps-radius-m", 1000, "--rerank-model", gps, "--rerank-model", nogps, "--out", rep)
        v = table(rep)
        for method in v.index:
            r = v.loc[method]
            acc = r["TP"] + r["FP"] if pd.notna(r["TP"]) else np.nan
            n = int(json.loads((d / f"ret{k}.metrics.json").read_text())["queries"])
            share = 100 * acc / n
            # precision counts the tile (a semi-positive localized 2 m off is a wrong tile); "loc
            # precision" counts the position: accepted and within 10 m, of the accepted
            rows.append({"city": d.name, "method": method, "SR@1": r["SR@1"], "accepted %": share,
                         "precision": r["R@1"], "loc precision": 100 * r["LS@10m"] / share if share else np.nan,
                         "LS@5m": r["LS@5m"], "LS@1m": r["LS@1m"], "ECE": r["ECE"], "ECE_chance": r["ECE_chance"], "ECE_p": r["ECE_p"],
                         "Brier": r["Brier"]})
    rows += pooled(a.out, a.test, k)
    df = pd.DataFrame(rows)
    keep = df["method"].str.startswith(("Retrieval", f"Slice-Loc posterior@{k}", f"oracle@{k}"))
    out = df[keep]
    fmt = {c: (lambda x: f"{x:.3f}") if c in ("ECE", "ECE_chance", "ECE_p", "Brier") else (lambda x: f"{x:.1f}")
           for c in out.columns if c not in ("city", "method")}
    print(out.to_string(index=False, formatters=fmt))
    out.to_csv(a.out / f"rerank_cities_k{k}.csv", index=False)


if __name__ == "__main__":
    main()
