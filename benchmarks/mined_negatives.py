"""Benchmark (not a test): what ``--set neg_mined=LOC_{city}.csv`` would add to a bev-net
training run. For the training panoramas of the cities whose mining run exists (``localize
--retrieval RET_{city}.csv --topk K`` on the training split), Slice-Loc's false positives (pairs
with lg NFA < tau whose tile misses the camera by more than ``neg_margin``) are compared with the
hard negatives the run precomputes without them (``pick_negatives``, RNG ``(seed, i)`` of the
panorama's index ``i`` in the run's record list, so ``--city`` must list the run's cities in its
order).

    .venv/bin/python benchmarks/mined_negatives.py --root R --split same_area_balanced_train.txt \
        --city N1 ... --city N20 --retrieval 'RET_{city}.csv' --mined 'LOC_{city}.csv' \
        [--negatives 5] [--near 4] [--seed 0] [--tau 0 --tau 1]

Prints per tau: the panoramas measured, the mined false positives, how many of them the
precomputed negatives already hold, and the panoramas whose negatives ``neg_mined`` changes.
"""

import argparse
import csv
import os
import tempfile
from pathlib import Path

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", required=True)
    ap.add_argument("--split", required=True)
    ap.add_argument("--city", action="append", required=True)
    ap.add_argument("--retrieval", required=True)
    ap.add_argument("--mined", required=True, help="LOC.csv path with {city}; cities without one are skipped")
    ap.add_argument("--negatives", type=int, default=5)
    ap.add_argument("--near", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tau", type=float, action="append", default=None)
    a = ap.parse_args()
    from slicecli.learned.bevnet.data import pick_negatives
    from slicecli.learned.negatives import negative_pools
    from slicecli.learned.records import training_records

    records, _ = training_records(a.root, a.city, a.split, None)
    mined_cities = [c for c in a.city if os.path.exists(a.mined.format(city=c))]
    base = negative_pools(a.root, mined_cities, a.split, retrieval=a.retrieval)
    for tau in a.tau or [0.0]:
        with tempfile.TemporaryDirectory() as tmp:
            for c in mined_cities:  # the pairs a localize --tau TAU run would accept (lg NFA is tau-free)
                with open(a.mined.format(city=c), newline="", encoding="utf-8") as fh, \
                        open(Path(tmp) / f"{c}.csv", "w", newline="", encoding="utf-8") as out:
                    w = csv.writer(out)
                    w.writerow(["query_id", "ref_id", "accepted"])
                    for r in csv.DictReader(fh):
                        w.writerow([r["query_id"], r["ref_id"], "true" if float(r["lg_nfa"]) < tau else "false"])
            mined = negative_pools(a.root, mined_cities, a.split, retrieval=a.retrieval,
                                   mined=str(Path(tmp) / "{city}.csv"))
        fps = held = changed = panos = 0
        for i, rec in enumerate(records):
            key = (rec.city, rec.query_id)
            if key not in mined:
                continue
            pb = {t.path for t in pick_negatives(base[key], a.negatives, a.near, np.random.default_rng([a.seed, i]))}
            pm = {t.path for t in pick_negatives(mined[key], a.negatives, a.near, np.random.default_rng([a.seed, i]))}
            fp = {t.path for t in mined[key] if t.kind == "sliceloc"}
            fps, held, changed, panos = fps + len(fp), held + len(fp & pb), changed + (pb != pm), panos + 1
        print(f"tau {tau:g}: {panos} panoramas of {len(mined_cities)} cities, {fps} mined false positives, "
              f"{held} already among the precomputed negatives, {changed} panoramas whose negatives change")


if __name__ == "__main__":
    main()
