"""Re-ranking retrieved candidates: one reference per query among its top K (issue 21).

Two rules (``RERANK_MODES``, ``localize --rerank-mode``): ``nfa`` (:func:`select`, the rule
below) and ``posterior`` (:func:`rerank`: the calibrated model of :mod:`slicecli.rerank.model`
over the evidence of :mod:`slicecli.rerank.features`, which keeps the rank-1 tile unless
another candidate is more probable by the calibrated margin, and accepts by a posterior
threshold).

The ``nfa`` rule (paper: validation of retrieved references):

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
RERANK_MODES = ("nfa", "posterior")

#: Columns :func:`rerank` adds to the candidates (LOC.rerank.csv carries them).
RERANK_COLUMNS = ("east_m", "north_m", "hypothesis", "support", "centrality", "posterior", "rerank_accepted")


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


def rerank(df, *, mode: str = "nfa", model=None, tau: float = 0.0, min_posterior: float | None = None,
           tile_size=None, n_slices: int = 12, radius_m: float | None = None, mpp=None):
    """Every candidate of ``df`` (LOC.csv's columns, several ranks per query) with its evidence
    (:data:`RERANK_COLUMNS`; ``posterior`` NaN without a model) and ``selected`` (one row per
    query: the ``nfa`` rule's pick or the ``posterior`` rule's) and ``rerank_accepted`` (the
    selected row is accepted: lg NFA < tau for ``nfa``, posterior >= ``min_posterior``
    (default: the model's) for ``posterior``; ``posterior`` is the model's calibrated chance of
    being right, :meth:`~slicecli.rerank.RerankModel.calibrated`). ``tile_size``: px (None: ``df["tile_size"]``);
    ``mpp``: the tiles' m/px (None: ``quarter_support`` unknown, and a model using it refuses the run).
    ``radius_m``: None = the model's, else 5 m. Returns a new DataFrame in ``df``'s row order, index 0..N-1."""
    import math

    from slicecli.rerank.features import RADIUS_M, candidate_features, padded
    from slicecli.rerank.model import pick

    if mode not in RERANK_MODES:
        raise ValueError(f"rerank mode must be one of {RERANK_MODES}, got {mode!r}")
    if mode == "posterior" and model is None:
        raise ValueError("rerank mode 'posterior' needs a model (slicecli calibrate --rerank)")
    if model is not None:
        tau, radius_m = model.tau, model.radius_m if radius_m is None else radius_m
    radius_m = RADIUS_M if radius_m is None else radius_m
    d = df.reset_index(drop=True)
    if not len(d):
        return d.assign(**{c: [] for c in RERANK_COLUMNS}, selected=[])
    ts = d["tile_size"].to_numpy(float) if tile_size is None else tile_size
    ev = candidate_features(d, tile_size=ts, n_slices=n_slices, tau=tau, radius_m=radius_m, mpp=mpp)
    if model is not None:
        X = ev[model.features].to_numpy(float)
        if np.isnan(X).any():
            bad = [f for f, c in zip(model.features, np.isnan(X).any(axis=0)) if c]
            from slicecli.errors import SlicecliError

            hints = {"gps_km": "gps_km: localize --retrieval a RET.csv retrieved with GPS",
                     "single": "single_*: the single shot (no --no-single-shot, an estimator that has one)",
                     "slice": "slice_score_*: an estimator with per-slice scores",
                     "quarter": "quarter_support: the run's meters_per_pixel (LOC.meta.json)"}
            why = [h for k, h in hints.items() if any(f.startswith(k) for f in bad)]
            raise SlicecliError(f"the re-ranking model uses {', '.join(bad)}, which this run lacks for some "
                                f"candidates ({'; '.join(why)})")
    # the selection compares the raw posteriors (the margin was calibrated on them); what is
    # reported and thresholded is the calibrated chance of being right (RerankModel.calibrated)
    q, pos, _ = padded(d["query_id"].to_numpy(), d["rank"].to_numpy(float))
    raw = model.posterior(X, q) if model is not None else np.full(len(d), np.nan)
    post = model.calibrated(raw) if model is not None else raw
    out = d.assign(**{c: ev[c].to_numpy() for c in RERANK_COLUMNS[:5]}, posterior=post)
    selected = np.zeros(len(d), bool)
    if mode == "nfa":
        rows = select(d.assign(_row=np.arange(len(d))), tau=tau)["_row"].to_numpy()
        ok = d["lg_nfa"].to_numpy(float)[rows] < tau
    else:
        rows = pick(raw, q, pos == 0, model.margin if model.margin is not None else math.inf)
        thr = model.min_posterior if min_posterior is None else min_posterior
        ok = post[rows] >= thr
    selected[rows] = True
    acc = np.zeros(len(d), bool)
    acc[rows] = ok
    out["selected"] = selected
    out["rerank_accepted"] = acc
    return out
