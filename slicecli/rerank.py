"""Re-ranking retrieved candidates by NFA (paper: validation of retrieved references).

With top-k tiles per query localized, a meaningful candidate (lg NFA < tau) with the lowest
lg NFA is the best-supported one. Where no candidate is meaningful, the NFA says each result
could be chance, so it should not override the retrieval: the rank-1 tile is kept
(``mode="meaningful"``, the default). ``mode="min"`` always takes the lowest lg NFA; on a
2-km synthetic city with a retrieval of R@1 61.5 % and bev slice poses that lowered R@1 to
56 %, while "meaningful" raised it to 67 %. Ties go to the better retrieval rank. Pure
function over a localization table; the report and ``localize --rerank`` share it.
"""

from __future__ import annotations

import numpy as np

MODES = ("meaningful", "min")


def select(df, *, topk: int | None = None, rerank: bool = True, tau: float = 0.0, mode: str = "meaningful"):
    """One row per query from a localization DataFrame with several refs per query.

    df needs ``query_id``, ``lg_nfa`` and ``rank`` (1 = best retrieval score). ``topk`` limits
    the candidates to ranks <= k. With ``rerank=False`` the rank-1 row is kept (plain retrieval).
    Returns a new DataFrame in order of first appearance of each query.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    d = df.copy()
    if topk is not None:
        d = d[d["rank"].astype(int) <= topk]
    d["_order"] = np.arange(len(d))
    first = d.groupby("query_id", sort=False)["_order"].min()
    if rerank:
        lg = d["lg_nfa"].astype(float)
        if mode == "meaningful":
            # non-meaningful candidates all rank as +inf: they tie, so the retrieval rank decides
            lg = lg.where(lg < tau, np.inf)
        d = d.assign(_lg=lg).sort_values(["query_id", "_lg", "rank", "_order"], kind="mergesort")
    else:
        d = d.sort_values(["query_id", "rank", "_order"], kind="mergesort")
    picked = d.groupby("query_id", sort=False).head(1).set_index("query_id")
    picked = picked.loc[first.sort_values().index].reset_index()
    return picked.drop(columns=[c for c in ("_order", "_lg") if c in picked.columns])
