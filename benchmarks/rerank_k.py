"""The K rule of docs/rerank.md (issue 31): the re-ranker's out-of-fold SR@1 by city folds on the
calibration cities for K = 5, 10, 20, with and without the GPS distance, and the cost per query.

    .venv/bin/python benchmarks/rerank_k.py DIR1 DIR2 DIR3

Each DIR: ``ret20.csv`` / ``loc20.csv`` (``retrieve --topk 20`` with the simulated GPS,
``localize --retrieval ret20.csv --topk 20``) and ``loc5.csv`` (the top-5 run, for its time).
The top-K candidates are the top-20 run's ranks <= K (the same pairs, the same estimates).
Prints, per mode, the out-of-fold SR@1 of each K, the K the rule takes (the smallest within 1 point
of the best) and localize's seconds per query at K = 5 and 20 (LOC.meta.json)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pandas as pd


def fit_k(dirs, k: int, gps: bool):
    from slicecli.calibrate import read_candidates
    from slicecli.rerank import MODEL_FEATURES, candidate_features, fit
    from slicecli.rerank.features import OPTIONAL_FEATURES

    tabs, evs = [], []
    for d in dirs:
        df, tile, slices, tau, mpp = read_candidates(d / "loc20.csv", d / "ret20.csv" if gps else None)
        df = df[df["rank"] <= k].reset_index(drop=True)
        evs.append(candidate_features(df, tile_size=tile, n_slices=slices, tau=tau, mpp=mpp))
        tabs.append(df.assign(_city=d.name))
    df, ev = pd.concat(tabs, ignore_index=True), pd.concat(evs, ignore_index=True)
    feats = [f for f in MODEL_FEATURES if f not in OPTIONAL_FEATURES or ev[f].notna().all()]
    m = fit(ev[feats].to_numpy(float), df["positive"].to_numpy(bool), (df["_city"] + ":" + df["query_id"]).to_numpy(),
            df["rank"].to_numpy(float), features=feats, tau=tau, groups=df["_city"].to_numpy())
    oracle = 100.0 * df.groupby(["_city", "query_id"])["positive"].any().mean()
    return {**m.summary, "oracle": oracle}


def seconds_per_query(loc: Path) -> float:
    meta = json.loads(loc.with_name(loc.stem + ".meta.json").read_text())
    s = meta["summary"]
    queries = len({r.split(",")[0] for r in loc.read_text().splitlines()[1:]})
    return float(s["seconds"]) / max(queries, 1)


def main(argv=None):
    dirs = [Path(d) for d in (argv or sys.argv[1:])]
    for gps in (True, False):
        res = {k: fit_k(dirs, k, gps) for k in (5, 10, 20)}
        best = max(r["oof_SR@1"] for r in res.values())
        chosen = min(k for k, r in res.items() if r["oof_SR@1"] >= best - 1.0)
        print(f"{'with' if gps else 'without'} GPS: " + ", ".join(
            f"K={k} SR@1 {r['oof_SR@1']:.1f} % (R@1 {r['oof_R@1']:.1f}, oracle@K {r['oracle']:.1f}, "
            f"accepted {r['oof_accepted']} of {r['queries']})"
            for k, r in res.items()) + f"; the rule takes K = {chosen}")
    for d in dirs:
        print(f"{d.name}: localize {seconds_per_query(d / 'loc5.csv'):.2f} s per query at K = 5, "
              f"{seconds_per_query(d / 'loc20.csv'):.2f} s at K = 20")


if __name__ == "__main__":
    main()
