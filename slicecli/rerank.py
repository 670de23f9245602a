"""Re-ranking retrieved candidates by NFA (paper: validation of retrieved references).

With top-k tiles per query localized, the candidate with the lowest lg NFA is the most
meaningful one; ties (including all-infinite) go to the better retrieval rank. Pure function
over a localization table; the report and ``localize --rerank`` share it.
"""

from __future__ import annotations

import numpy as np


def select(df, *, topk: int | None = None, rerank: bool = True):
    """One row per query from a localization DataFrame with several refs per query.

    df needs ``query_id``, ``lg_nfa`` and ``rank`` (1 = best retrieval score). ``topk`` limits
    the candidates to ranks <= k. With ``rerank=False`` the rank-1 row is kept (plain retrieval).
    Returns a new DataFrame in order of first appearance of each query.
    """
    d = df.copy()
    if topk is not None:
        d = d[d["rank"].astype(int) <= topk]
    d["_order"] = np.arange(len(d))
    first = d.groupby("query_id", sort=False)["_order"].min()
    if rerank:
        d = d.assign(_lg=d["lg_nfa"].astype(float)).sort_values(["query_id", "_lg", "rank", "_order"], kind="mergesort")
    else:
        d = d.sort_values(["query_id", "rank", "_order"], kind="mergesort")
    picked = d.groupby("query_id", sort=False).head(1).set_index("query_id")
    picked = picked.loc[first.sort_values().index].reset_index()
    return picked.drop(columns=[c for c in ("_order", "_lg") if c in picked.columns])
