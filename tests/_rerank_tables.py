"""Localization tables for the re-ranking tests: several candidates per query, LOC.csv columns."""

import numpy as np
import pandas as pd

from slicecli.geo import local_to_latlon

LAT0, LON0 = 41.88, -87.63
TILE = 640


def make_table(n_queries, k=5, *, seed=0, p_rank1=0.6, nfa_informative=False):
    """A run whose positive is rank 1 for ~``p_rank1`` of the queries and some other rank (or
    absent, 10 %) otherwise. lg NFA, inliers, estimates and centrality carry no information
    unless ``nfa_informative`` (then the positive's lg NFA is 6 lower on average)."""
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n_queries):
        u = rng.random()
        pos_rank = 1 if u < p_rank1 else (int(rng.integers(2, k + 1)) if u < 0.9 else 0)
        for r in range(1, k + 1):
            right = r == pos_rank
            lg = rng.normal(-6.0 if (right and nfa_informative) else 0.0, 4.0)
            e, n = rng.uniform(-300, 300, 2)
            lat, lon = local_to_latlon(e, n, LAT0, LON0)
            rows.append({"query_id": f"q{i}", "ref_id": f"t{i}_{r}", "rank": r, "lg_nfa": lg,
                         "n_inliers": int(rng.integers(2, 13)), "x": rng.uniform(0, TILE), "y": rng.uniform(0, TILE),
                         "lat": float(lat), "lon": float(lon), "retrieval_score": 1.0 - 0.05 * r + rng.normal(0, 0.01),
                         "positive": right, "tile_size": TILE})
    return pd.DataFrame(rows)


def write_run(df, path, *, slices=12, tau=0.0):
    """Write ``df`` as LOC.csv with the LOC.meta.json that calibrate --rerank reads."""
    import json

    df.drop(columns=["tile_size"]).assign(positive=df["positive"].map({True: "true", False: "false"})).to_csv(
        path, index=False)
    path.with_name(path.stem + ".meta.json").write_text(json.dumps(
        {"tile_size": int(df["tile_size"].iloc[0]), "settings": {"slices": slices, "tau": tau}}))
    return path
