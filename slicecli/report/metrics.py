"""The report's metrics (SPEC 6), pure functions of boolean and float arrays; rates in %, 0/0 is
NaN. Reference validation: :func:`confusion` (TP, FP, TN, FN, PoTN, RoTN, F1, Acc, R@1, avg_m);
localization accuracy: :func:`accuracy_row` (errors in m and deg, shares below the
:data:`LOC_THRESHOLDS_M` / :data:`ORI_THRESHOLDS_DEG`, RoTN with negative = error >
:data:`NEGATIVE_M`); :func:`most_confident` for comparisons at the same count."""

from __future__ import annotations

import math

import numpy as np

VALIDATION_COLUMNS = ["method", "TP", "FP", "TN", "FN", "PoTN", "RoTN", "F1", "Acc", "R@1", "avg_m"]
RANDOM_COLUMNS = ["split", "PoTN", "RoTN", "F1", "Acc"]
LOC_THRESHOLDS_M = (1, 3, 5, 8, 10)
ORI_THRESHOLDS_DEG = (1, 3, 5, 8, 10)
ACCURACY_COLUMNS = (["method", "filtered", "count", "PoS", "loc_mean_m", "loc_median_m", "ori_mean_deg",
                     "ori_median_deg"] + [f"loc_lt{t}m" for t in LOC_THRESHOLDS_M]
                    + [f"ori_lt{t}deg" for t in ORI_THRESHOLDS_DEG] + ["share_gt10m", "RoTN"])
NEGATIVE_M = 10.0  # m; SPEC 6: a localization with a larger error is a negative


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
