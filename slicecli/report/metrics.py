"""The report's metrics (SPEC 6), pure functions of boolean and float arrays; rates in %, 0/0 is
NaN. Reference validation: :func:`confusion` (TP, FP, TN, FN, PoTN, RoTN, F1, Acc, R@1, avg_m);
localization accuracy: :func:`accuracy_row` (errors in m and deg, shares below the
:data:`LOC_THRESHOLDS_M` / :data:`ORI_THRESHOLDS_DEG`, RoTN with negative = error >
:data:`NEGATIVE_M`); :func:`most_confident` for comparisons at the same count.

Re-ranking (SPEC 6), over ALL queries of the study: :func:`query_rates` (SR@1, LS@10m, LS@5m
of a per-query selection), :func:`oracle_rows` (oracle@K, oracle-loc@K), :func:`precision_curve`
(precision against accepted share over a score's thresholds) and :func:`selection_metrics`, the
one call a validation row of a per-query selection needs (a re-ranker's row included)."""

from __future__ import annotations

import math

import numpy as np

LS_THRESHOLDS_M = (10, 5, 1)  # m; SPEC 6: LS@10m, LS@5m; LS@1m: UnifyGeo's 1-m localization recall
QUERY_COLUMNS = ["SR@1"] + [f"LS@{t}m" for t in LS_THRESHOLDS_M]
#: a probability score's calibration over a row's selections (posterior rows only): ECE (10 bins), the
#: median ECE a calibrated posterior shows on the same rows by chance and the p-value of "calibrated"
#: (:func:`slicecli.rerank.model.ece_chance`), and Brier
CALIBRATION_COLUMNS = ["ECE", "ECE_chance", "ECE_p", "Brier"]
#: posterior_selections.csv: each probability row's selections, one line per query
SELECTION_COLUMNS = ["method", "query_id", "ref_id", "posterior", "right", "accepted"]
VALIDATION_COLUMNS = ["method", "TP", "FP", "TN", "FN", "PoTN", "RoTN", "F1", "Acc", "R@1", "avg_m", *QUERY_COLUMNS,
                      *CALIBRATION_COLUMNS]
RANDOM_COLUMNS = ["split", "PoTN", "RoTN", "F1", "Acc"]
LOC_THRESHOLDS_M = (1, 3, 5, 8, 10)
ORI_THRESHOLDS_DEG = (1, 3, 5, 8, 10)
ACCURACY_COLUMNS = (["method", "filtered", "count", "PoS", "loc_mean_m", "loc_median_m", "ori_mean_deg",
                     "ori_median_deg"] + [f"loc_lt{t}m" for t in LOC_THRESHOLDS_M]
                    + [f"ori_lt{t}deg" for t in ORI_THRESHOLDS_DEG] + ["share_gt10m", "RoTN"])
NEGATIVE_M = 10.0  # m; SPEC 6: a localization with a larger error is a negative
ORACLE_LOC_M = 10.0  # m; SPEC 6: oracle-loc@K counts a candidate localized within this
#: whether a higher score is the more confident one (accept iff lg NFA < tau; posterior >= p)
HIGHER_IS_BETTER = {"lg_nfa": False, "posterior": True}
#: scores that are probabilities of being right (their rows get ECE, Brier and a reliability diagram)
PROBABILITY_SCORES = ("posterior",)


def _pct(num, den):
    return 100.0 * num / den if den else math.nan


def f1(p, r):
    """Harmonic mean of two rates (here PoTN and RoTN, in %); NaN if either is NaN."""
    if not (np.isfinite(p) and np.isfinite(r)):
        return math.nan
    return 0.0 if p + r == 0 else 2 * p * r / (p + r)


def confusion(right, accepted, err_m=None) -> dict:
    """Reference-validation counts and rates (SPEC 6) for boolean arrays; rates in %."""
    right = np.asarray(right, bool)
    acc = np.asarray(accepted, bool)
    tp = int((right & acc).sum())
    fp = int((~right & acc).sum())
    tn = int((~right & ~acc).sum())
    fn = int((right & ~acc).sum())
    potn, rotn = _pct(tn, tn + fn), _pct(tn, tn + fp)
    out = {"TP": tp, "FP": fp, "TN": tn, "FN": fn, "PoTN": potn, "RoTN": rotn, "F1": f1(potn, rotn),
           "Acc": _pct(tp + tn, len(right)), "R@1": _pct(tp, tp + fp)}
    if err_m is not None:
        e = np.asarray(err_m, float)[acc]
        out["avg_m"] = float(e.mean()) if len(e) else math.nan
    return out


def accuracy_row(method, filtered, loc_err, ori_err, kept, n_all=None) -> dict:
    """One accuracy.csv row: stats of the kept results, RoTN over all (negative = > 10 m)."""
    loc_err = np.asarray(loc_err, float)
    ori_err = np.asarray(ori_err, float)
    kept = np.asarray(kept, bool)
    n_all = len(loc_err) if n_all is None else n_all
    le, oe = loc_err[kept], ori_err[kept]
    cnt = int(kept.sum())

    def stat(f, x):
        return float(f(x)) if len(x) else math.nan

    row = {"method": method, "filtered": "true" if filtered else "false", "count": cnt, "PoS": _pct(cnt, n_all),
           "loc_mean_m": stat(np.mean, le), "loc_median_m": stat(np.median, le),
           "ori_mean_deg": stat(np.mean, oe), "ori_median_deg": stat(np.median, oe)}
    for t in LOC_THRESHOLDS_M:
        row[f"loc_lt{t}m"] = _pct(int((le < t).sum()), cnt)
    for t in ORI_THRESHOLDS_DEG:
        row[f"ori_lt{t}deg"] = _pct(int((oe < t).sum()), cnt)
    row["share_gt10m"] = _pct(int((le > NEGATIVE_M).sum()), cnt)
    neg = loc_err > NEGATIVE_M
    row["RoTN"] = _pct(int((neg & ~kept).sum()), int(neg.sum()))
    return row


def most_confident(score, count):
    """Boolean mask of the ``count`` highest scores (ties: earlier first)."""
    score = np.asarray(score, float)
    order = np.argsort(-np.nan_to_num(score, nan=-np.inf), kind="stable")
    m = np.zeros(len(score), bool)
    m[order[:count]] = True
    return m


def _query_count(query_ids, chosen, what):
    """Q = number of distinct ``query_ids``; ValueError if ``chosen`` (ids) holds one outside."""
    qs = np.unique(np.asarray(query_ids, dtype=object).astype(str))
    ch = np.asarray(chosen, dtype=object).astype(str)
    out = ~np.isin(ch, qs)
    if out.any():
        raise ValueError(f"{what}: query {str(ch[out][0])!r} is not among the study's queries")
    return len(qs)


def query_rates(query_id, right, accepted, err_m, query_ids) -> dict:
    """SR@1, LS@10m, LS@5m (%, SPEC 6) of a selection of one reference per query, over ALL queries.

    ``query_id`` (N,): the queries that have a selection (unique, each one of ``query_ids``);
    ``right`` (N,) bool: the selected reference is the query's positive tile; ``accepted`` (N,)
    bool; ``err_m`` (N,) m: the world-position error of the selection's estimate (NaN: none).
    ``query_ids``: every query of the study, the denominator Q (distinct ids); a query without a
    selection (no retrieved tile, no localized candidate) counts as neither right nor localized.
    SR@1 = 100 #right / Q (accepted or not); LS@X m = 100 #(accepted and err_m < X) / Q, so a
    semi-positive localized within X m counts for LS, not for SR@1. Q = 0: NaN."""
    qid = np.asarray(query_id, dtype=object)
    if len(np.unique(qid.astype(str))) != len(qid):
        raise ValueError("query_rates: a query has two selections")
    n = _query_count(query_ids, qid, "query_rates")
    right = np.asarray(right, bool)
    acc = np.asarray(accepted, bool)
    err = np.asarray(err_m, float)
    out = {"SR@1": _pct(int(right.sum()), n)}
    for t in LS_THRESHOLDS_M:
        out[f"LS@{t}m"] = _pct(int((acc & (err < t)).sum()), n)
    return out


def oracle_rows(loc, query_ids, k: int) -> list:
    """The two oracle rows of validation.csv (SPEC 6) for candidates of rank <= ``k``, as % of
    all ``query_ids`` (distinct; a query without candidates counts as a miss):

    * ``oracle@k``: ``SR@1`` = share of queries whose positive tile is among their top-k
      candidates (what a perfect selection could reach);
    * ``oracle-loc@k``: ``LS@10m`` / ``LS@5m`` = share of queries with some top-k candidate
      localized within 10 / 5 m (``loc_err_m`` < X: world metres, any tile, a semi-positive
      included). Acceptance is ignored (lg NFA not looked at): what a perfect selection *and*
      acceptance rule could reach, so it bounds the LS columns of every row.

    The other columns stay empty (None). ``loc``: DataFrame with ``query_id``, ``rank``,
    ``right`` (bool) and ``loc_err_m`` (m, NaN = not localized), any number of rows per query."""
    rk = loc["rank"].to_numpy(float)
    c = loc[rk <= k]
    qid = c["query_id"].to_numpy(dtype=object)
    n = _query_count(query_ids, qid, "oracle_rows")
    right = c["right"].to_numpy(bool)
    err = c["loc_err_m"].to_numpy(float)

    def share(mask):
        return _pct(len(np.unique(qid[mask].astype(str))), n)

    return [{"method": f"oracle@{k}", "SR@1": share(right)},
            {"method": f"oracle-loc@{k}", **{f"LS@{t}m": share(err < t) for t in LS_THRESHOLDS_M}}]


def precision_curve(score, correct, n_queries: int, higher_is_better: bool):
    """(share (T,) %, precision (T,) %) of a selection over every threshold of its ``score``.

    ``score`` (N,), ``correct`` (N,) bool of the N selected queries; ``n_queries``: all queries
    of the study (the share's denominator). Threshold t accepts the scores at least as confident
    as t (``higher_is_better``: score >= t, else score <= t, e.g. lg NFA); one point per distinct
    score, ties entering together, in order of growing share. share = 100 accepted / n_queries,
    precision = 100 correct accepted / accepted (R@1 after filtering). NaN scores and the never
    accepted end (+inf lg NFA, -inf posterior) are left out: no threshold accepts them. Empty
    arrays when nothing can be accepted or ``n_queries`` is 0."""
    conf = np.asarray(score, float) * (1.0 if higher_is_better else -1.0)
    correct = np.asarray(correct, bool)
    keep = ~np.isnan(conf) & (conf > -np.inf)
    conf, correct = conf[keep], correct[keep]
    order = np.argsort(-conf, kind="stable")
    conf, correct = conf[order], correct[order]
    if not len(conf) or not n_queries:
        return np.zeros(0), np.zeros(0)
    last = np.flatnonzero(np.r_[conf[1:] != conf[:-1], True])  # the end of each tie group
    cnt = last + 1.0
    hits = np.cumsum(correct)[last]
    return 100.0 * cnt / n_queries, 100.0 * hits / cnt


def candidate_pairs(loc):
    """The candidate table's pairs, once each: ``query_id``, ``ref_id``, ``right``, ``loc_err_m``
    (the look-up :func:`selection_metrics` makes; computed once for a report's rows)."""
    key = ["query_id", "ref_id"]
    return loc[key + ["right", "loc_err_m"]].drop_duplicates(key)


def selection_metrics(sel, loc, query_ids, accepted, err_m=None, score=None, higher_is_better=None,
                      pairs=None) -> dict:
    """The metrics of one validation.csv row of a per-query selection (the interface for
    re-rankers' rows): :func:`confusion` over the selected queries plus :func:`query_rates` over
    all ``query_ids``, and with ``score`` a ``"_curve"`` entry for the precision/share plot.

    ``sel``: DataFrame, one row per selected query (``query_id``, ``ref_id``; ``score``'s column
    when given), in the order the row's means are taken. ``loc``: the full candidate table
    (LOC.csv as :class:`slicecli.report.inputs.ReportData` holds it: ``query_id``, ``ref_id``,
    ``right``, ``loc_err_m``); each selected pair's ``right`` and ``loc_err_m`` come from it
    (ValueError for a pair it lacks). ``query_ids``: all queries of the study (the SR@1 / LS
    denominator). ``accepted`` (N,) bool, aligned with ``sel``'s rows. ``err_m`` (N,) m:
    overrides ``loc_err_m`` for avg_m and LS (e.g. a tile-centre distance). ``score``: a column of
    ``sel`` whose thresholds the plot sweeps (``lg_nfa``: lower is more confident; ``posterior``:
    higher is; any other name needs ``higher_is_better``). ``pairs``: :func:`candidate_pairs` of
    ``loc`` when already computed (several rows of one report).

    Returns {TP, FP, TN, FN, PoTN, RoTN, F1, Acc, R@1, avg_m, SR@1, LS@10m, LS@5m, LS@1m}, with
    a probability ``score`` (:data:`PROBABILITY_SCORES`) its ECE, ECE_chance, ECE_p, Brier,
    ``"_reliability"`` (:func:`slicecli.rerank.model.reliability`'s bins) and ``"_selections"``
    (the arrays ``query_id, ref_id, posterior, right, accepted``: what the calibration columns are
    computed from, so several cities' can be pooled), and with ``score`` ``"_curve"``: {"score": name, "share", "precision": :func:`precision_curve`'s
    arrays, "point": (share, precision) of ``accepted``} (a key csv_text and report.md skip)."""
    import pandas as pd

    key = ["query_id", "ref_id"]
    cand = candidate_pairs(loc) if pairs is None else pairs
    m = pd.DataFrame({"query_id": sel["query_id"].to_numpy(), "ref_id": sel["ref_id"].to_numpy()}).merge(
        cand, on=key, how="left")
    if m["right"].isna().any():
        r = m[m["right"].isna()].iloc[0]
        raise ValueError(f"selected pair ({r['query_id']}, {r['ref_id']}) is not among the candidates")
    right = m["right"].to_numpy(bool)
    acc = np.asarray(accepted, bool)
    err = m["loc_err_m"].to_numpy(float) if err_m is None else np.asarray(err_m, float)
    out = {**confusion(right, acc, err), **query_rates(m["query_id"].to_numpy(), right, acc, err, query_ids)}
    if score is not None:
        hib = higher_is_better if higher_is_better is not None else HIGHER_IS_BETTER.get(score)
        if hib is None:
            raise ValueError(f"score {score!r}: say whether higher is more confident (higher_is_better)")
        n = _query_count(query_ids, [], "selection_metrics")
        share, prec = precision_curve(sel[score].to_numpy(float), right, n, hib)
        out["_curve"] = {"score": score, "share": share, "precision": prec,
                         "point": (_pct(int(acc.sum()), n), out["R@1"])}
        if score in PROBABILITY_SCORES:  # its value claims the chance of being right: how well it does
            from slicecli.rerank.model import brier, ece, ece_chance, reliability

            pr = sel[score].to_numpy(float)
            out["ECE"], out["Brier"] = ece(pr, right), brier(pr, right)
            out["ECE_chance"], out["ECE_p"] = ece_chance(pr, right)
            out["_reliability"] = reliability(pr, right)
            out["_selections"] = {"query_id": m["query_id"].to_numpy(object), "ref_id": m["ref_id"].to_numpy(object),
                                  "posterior": pr, "right": right, "accepted": acc}
    return out
