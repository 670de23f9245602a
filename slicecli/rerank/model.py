"""The re-ranker's posterior: P(candidate is the positive tile | its evidence), a linear model
over :data:`slicecli.rerank.features.MODEL_FEATURES`, small enough to read, in one of two
forms (:data:`FORMS`, :attr:`RerankModel.form`):

* ``listwise`` (the default since issue 31): a multinomial (conditional) logit over each
  query's list. A candidate's utility is ``u_i = z_i . coef + intercept``; the list's options are
  its candidates and "the positive is not in the list" (utility 0), so
  ``P_i = exp(u_i) / (1 + sum_j exp(u_j))`` over the query's candidates j. The candidates of a
  query compete for one positive, which is what the selection asks; the posteriors of a list sum
  to at most 1.
* ``logistic``: each candidate on its own, ``P_i = sigmoid(u_i)`` (every model before; a JSON
  without ``form`` is one).

Fit (:func:`fit`): the features are standardised (mean, scale of the calibration table), then
the L2-penalised log-likelihood is maximised by Newton's method (``ridge`` per candidate on the
standardised coefficients, never on the intercept; both likelihoods are concave). Two decision settings are calibrated on
out-of-fold posteriors (``folds`` splits by query, each fold predicted by a model fitted on the
others), so they measure what the model does on queries it has not seen:

* ``margin``: the selection leaves the retrieval's rank 1 only for a candidate whose posterior
  exceeds rank 1's by more than ``margin``. Each margin on the grid of the out-of-fold
  differences is scored by its net gain (queries it turns right minus those it turns wrong); the
  best is kept only if its net gain is at least ``z`` standard deviations of a sign test
  (``net >= z * sqrt(changed)``); otherwise the margin is +inf and the re-ranker keeps rank 1 for
  every query -- "never worse by construction" where the evidence cannot beat the retrieval.
* ``calibration``: ``(a, b)`` of a Platt map ``sigmoid(a logit(p) + b)`` fitted on the
  out-of-fold posteriors of the *selected* candidates against whether they are right, so that
  the reported posterior of a selection is the chance that it is right (the raw posterior of the
  most probable candidate is biased: it is a maximum, and folds by city see other cities' shift);
  ``a >= 0``, so the map keeps the order and the selection (which compares raw posteriors) is
  unchanged.
* ``min_posterior``: the acceptance threshold on the calibrated posterior, by Learn-then-Test
  (Angelopoulos et al. 2021) with fixed-sequence testing: each threshold t's hypothesis
  "precision(posterior >= t) < target_precision" is tested by its exact binomial p-value on
  the out-of-fold selections at level ``delta``, in an order fixed before the data is seen: t
  from the target itself (on a calibrated scale a posterior >= the target promises it by its
  own value) down the grid :data:`LTT_GRID`, stopping at the first hypothesis not rejected.
  Every rejected threshold then has precision >= the target, all at once, with probability
  >= 1 - ``delta`` over the draw of the calibration queries -- for new queries drawn like them
  (exchangeable with them: docs/rerank.md says what breaks that). The lowest rejected threshold
  is kept; +inf (accept nothing, ``null`` in the JSON) where the first is not rejected.

The JSON (:meth:`RerankModel.save`) holds the features, coefficients, standardisation, the
decision settings, the calibration table's summary and a fingerprint of the feature
definitions; :meth:`RerankModel.load` refuses a model fitted on other features in one line.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.rerank.features import FEATURES_VERSION, MODEL_FEATURES

FORMAT = "slicecli-rerank-model"
#: the posterior's forms (module docstring); :func:`fit`'s default first
FORMS = ("listwise", "logistic")


def check_form(form) -> str:
    """``form`` if it is one of :data:`FORMS`, else ValueError (the one check of every caller)."""
    if form not in FORMS:
        raise ValueError(f"form must be one of {', '.join(FORMS)}, got {form!r}")
    return form


def fingerprint(features) -> str:
    """What the feature definitions of this code are, for ``features`` (names, in order)."""
    text = json.dumps({"features": list(features), "version": FEATURES_VERSION,
                       "definitions": [MODEL_FEATURES.get(f) for f in features]}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass
class RerankModel:
    """A fitted posterior and its decision settings.

    features:  model inputs (names of MODEL_FEATURES), in the order of ``coef``
    coef, intercept: logistic coefficients on the standardised features
    mean, scale:     the standardisation ((x - mean) / scale)
    margin:    posterior gain over rank 1 needed to leave it (+inf: always keep rank 1)
    min_posterior: accept a selection iff its posterior >= this
    radius_m, tau: the agreement radius (m) and the NFA threshold the features were made with
    summary:   what the calibration table gave (counts, out-of-fold SR@1 and R@1, ...)
    form:      "listwise" or "logistic" (:data:`FORMS`); a JSON without it is "logistic"
    """

    features: list
    coef: list
    intercept: float
    mean: list
    scale: list
    margin: float = math.inf
    min_posterior: float = 0.5
    radius_m: float = 5.0
    tau: float = 0.0
    summary: dict = field(default_factory=dict)
    calibration: list | None = None  # Platt (a, b) of the selections' posterior; None: identity
    form: str = "logistic"  # what the models before FORMS were; fit() writes "listwise"

    def __post_init__(self):
        check_form(self.form)

    def posterior(self, X, q=None) -> np.ndarray:
        """The raw P(positive) of the rows of ``X`` ((N, F) in :attr:`features` order): what the
        selection compares (with :attr:`margin`). ``q`` (N,): each row's query index 0..Q-1; the
        ``listwise`` form needs it (a row's posterior depends on its list), ``logistic`` ignores it."""
        if self.form == "listwise" and q is None:
            raise ValueError("a listwise posterior needs each row's query (q)")
        z = (np.asarray(X, float) - np.asarray(self.mean)) / np.asarray(self.scale)
        return form_posterior(self.form, z, self.coef, self.intercept, q)

    def calibrated(self, p) -> np.ndarray:
        """Raw posteriors ``p`` -> the calibrated chance that a selection with that posterior is
        right (:attr:`calibration`; the identity without one): what acceptance thresholds and
        what LOC.rerank.csv's ``posterior`` column holds."""
        return platt(p, self.calibration)

    def save(self, path) -> Path:
        from slicecli.atomic import atomic_open

        d = {"format": FORMAT, "fingerprint": fingerprint(self.features), **asdict(self)}
        d["margin"] = None if math.isinf(self.margin) else self.margin  # JSON has no infinity
        d["min_posterior"] = None if math.isinf(self.min_posterior) else self.min_posterior  # accept nothing
        with atomic_open(path) as fh:
            fh.write(json.dumps(d, indent=2) + "\n")
        return Path(path)

    @classmethod
    def load(cls, path) -> "RerankModel":
        """Read a model JSON; a wrong format, a feature this code does not know or a fingerprint
        of other feature definitions is a one-line error naming the file."""
        try:
            d = json.loads(Path(path).read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise SlicecliError("re-ranking model not found", path=path) from None
        except (OSError, ValueError) as exc:
            raise SlicecliError(f"not a re-ranking model JSON ({exc})", path=path) from None
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise SlicecliError(f"not a re-ranking model (format is not {FORMAT!r}; "
                                f"write one with `slicecli calibrate --rerank`)", path=path)
        feats = d.get("features")
        unknown = [f for f in feats or [] if f not in MODEL_FEATURES]
        if not isinstance(feats, list) or unknown or d.get("fingerprint") != fingerprint(feats):
            raise SlicecliError(f"model fitted on other features ({', '.join(unknown) or 'fingerprint differs'}): "
                                f"recalibrate with this version's `slicecli calibrate --rerank`", path=path)
        d = {k: v for k, v in d.items() if k not in ("format", "fingerprint")}
        d["margin"] = math.inf if d.get("margin") is None else float(d["margin"])
        if "min_posterior" in d:
            d["min_posterior"] = math.inf if d["min_posterior"] is None else float(d["min_posterior"])
        try:
            m = cls(**d)
        except (TypeError, ValueError) as exc:
            raise SlicecliError(f"not a re-ranking model ({exc})", path=path) from None
        if not (len(m.coef) == len(m.mean) == len(m.scale) == len(feats)):
            raise SlicecliError("coef, mean and scale must have one entry per feature", path=path)
        return m


def _sigmoid(t):
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(t, float)))  # stable for any |t|


def logistic_fit(Z, y, *, ridge: float = 1e-3, iters: int = 50):
    """(coef, intercept) maximising the L2-penalised log-likelihood of labels ``y`` (0/1) on
    standardised features ``Z`` (N, F), by Newton steps; the intercept is not penalised."""
    Z = np.asarray(Z, float)
    y = np.asarray(y, float)
    A = np.c_[Z, np.ones(len(Z))]
    w = np.zeros(A.shape[1])
    pen = np.full(A.shape[1], ridge * len(Z))
    pen[-1] = 0.0
    for _ in range(iters):
        p = _sigmoid(A @ w)
        g = A.T @ (p - y) + pen * w
        H = (A * (p * (1 - p))[:, None]).T @ A + np.diag(pen) + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(H, g)
        w -= step
        if np.max(np.abs(step)) < 1e-10:
            break
    return w[:-1], float(w[-1])


def _list_sums(q, v, Q):
    """(Q, ...) per-query sums of the rows of ``v`` (N, ...), in row order (np.add.at: the same
    sums on every CPU, no BLAS)."""
    out = np.zeros((Q,) + v.shape[1:])
    np.add.at(out, q, v)
    return out


def _listwise_terms(u, q, Q):
    """``(P (N,), lse (Q,))``: each row's listwise posterior and each list's
    ``log(1 + sum_j exp(u_j))``, shifted by the list's max(0, max u) so no exponential overflows."""
    top = np.zeros(Q)
    np.maximum.at(top, q, u)
    e = np.exp(u - top[q])
    den = np.exp(-top) + _list_sums(q, e, Q)
    return e / den[q], np.log(den) + top


def listwise_posterior(u, q) -> np.ndarray:
    """P_i = exp(u_i) / (1 + sum_{j in i's list} exp(u_j)) of utilities ``u`` (N,) with query
    indices ``q`` (N,) (the listwise form of the module docstring; "not in the list" is the 1)."""
    u = np.asarray(u, float)
    q = np.asarray(q, int)
    return _listwise_terms(u, q, int(q.max()) + 1 if len(q) else 0)[0]


def listwise_fit(Z, y, q, *, ridge: float = 1e-3, iters: int = 100):
    """(coef, intercept) maximising the L2-penalised multinomial log-likelihood of the listwise
    form on standardised features ``Z`` (N, F), labels ``y`` (N,) 0/1 and query indices ``q`` (N,).

    A list with no positive observed "not in the list"; a list with c >= 1 positives observed each
    of them (c draws from the same list; one in VIGOR's layout): log-likelihood
    ``sum_i y_i u_i - sum_q max(c_q, 1) log(1 + sum_{j in q} exp(u_j))``. Newton steps with
    backtracking on the penalised objective (concave, so it converges); ``ridge * N`` on the
    coefficients, none on the intercept, as :func:`logistic_fit`."""
    Z = np.asarray(Z, float)
    y = np.asarray(y, float)
    q = np.asarray(q, int)
    Q = int(q.max()) + 1 if len(q) else 0
    A = np.c_[Z, np.ones(len(Z))]
    c = np.maximum(_list_sums(q, y, Q), 1.0)  # draws per list
    pen = np.full(A.shape[1], ridge * len(Z))
    pen[-1] = 0.0

    def objective(w):
        u = A @ w
        P, lse = _listwise_terms(u, q, Q)
        return float(np.sum(c * lse) - y @ u + 0.5 * pen @ (w * w)), P

    w = np.zeros(A.shape[1])
    f, P = objective(w)
    for _ in range(iters):
        cP = c[q] * P
        g = A.T @ (cP - y) + pen * w
        S = _list_sums(q, A * P[:, None], Q)  # (Q, F+1): each list's A^T P
        H = (A * cP[:, None]).T @ A - (S * c[:, None]).T @ S + np.diag(pen) + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(H, g)
        t = 1.0
        while True:  # backtracking: a full Newton step can overshoot where a list's P saturates
            f_new, P_new = objective(w - t * step)
            if f_new <= f or t < 1e-8:
                break
            t *= 0.5
        w, f, P = w - t * step, f_new, P_new
        if np.max(np.abs(t * step)) < 1e-10:
            break
    return w[:-1], float(w[-1])


def form_fit(form: str, Z, y, q, *, ridge: float = 1e-3):
    """(coef, intercept) of ``form`` (:data:`FORMS`) on standardised ``Z``: :func:`listwise_fit`
    or :func:`logistic_fit` (which ignores ``q``)."""
    if check_form(form) == "listwise":
        return listwise_fit(Z, y, q, ridge=ridge)
    return logistic_fit(Z, y, ridge=ridge)


def form_posterior(form: str, Z, coef, intercept, q) -> np.ndarray:
    """The raw posterior of ``form`` on standardised ``Z`` (N, F) with query indices ``q``."""
    u = np.asarray(Z, float) @ np.asarray(coef, float) + intercept
    return listwise_posterior(u, q) if form == "listwise" else _sigmoid(u)


def standardise(X):
    """(mean, scale) of the columns of ``X``; a constant column gets scale 1 (its coefficient
    then only meets the penalty and stays 0)."""
    X = np.asarray(X, float)
    mean = X.mean(axis=0)
    sd = X.std(axis=0)
    return mean, np.where(sd > 0, sd, 1.0)


def fold_of(query_ids, folds: int) -> np.ndarray:
    """A fold per row from a hash of its query id: stable, and every candidate of a query in one
    fold (each distinct id hashed once)."""
    import zlib

    import pandas as pd

    codes, ids = pd.factorize(np.asarray(query_ids, dtype=object), sort=False)
    return np.array([zlib.crc32(str(u).encode()) % folds for u in ids], dtype=int)[codes]


def pick(posterior, q, is_rank1, margin: float):
    """Per query (``q``: query index 0..Q-1 of each row), the row selected: the most probable
    candidate if its posterior exceeds rank 1's by more than ``margin``, else the rank-1 row.
    Ties go to the earlier row (candidates come in rank order). Returns row indices (Q,)."""
    posterior = np.asarray(posterior, float)
    Q = int(q.max()) + 1 if len(q) else 0
    order = np.lexsort((np.arange(len(q)), -posterior, q))
    first = np.r_[0, np.flatnonzero(np.diff(q[order])) + 1] if len(q) else np.array([], int)
    best = order[first]
    r1 = np.full(Q, -1)
    r1[q[is_rank1]] = np.flatnonzero(is_rank1)
    has_r1 = r1 >= 0
    keep = has_r1 & ~(posterior[best] - posterior[np.where(has_r1, r1, 0)] > margin)
    return np.where(keep, r1, best)


def _tie_group_ends(score_desc):
    """Indices of the last element of each run of equal values in a descending-sorted array:
    thresholds ``score >= t`` accept whole tie groups, so the cumulative sums are read there."""
    return np.flatnonzero(np.r_[score_desc[1:] != score_desc[:-1], True]) if len(score_desc) else np.zeros(0, int)


def choose_margin(posterior, q, is_rank1, y, *, z: float = 2.0):
    """The margin of the module docstring from (out-of-fold) posteriors; returns (margin, net
    gain, queries changed). Every observed gain m of a query whose best candidate is not rank 1
    is a candidate threshold (switch iff gain >= m); the largest net gain passing the sign test
    wins, ties to the smallest m. One sort and two cumulative sums (O(Q log Q))."""
    posterior = np.asarray(posterior, float)
    base = pick(posterior, q, is_rank1, math.inf)
    best = pick(posterior, q, is_rank1, -math.inf)
    moved = best != base
    gain = (posterior[best] - posterior[base])[moved]
    delta = (y[best].astype(int) - y[base].astype(int))[moved]  # +1 turned right, -1 turned wrong
    order = np.argsort(-gain, kind="stable")
    gain, delta = gain[order], delta[order]
    last = _tie_group_ends(gain)
    net, changed = np.cumsum(delta)[last], np.cumsum(delta != 0)[last]
    ok = np.flatnonzero((net > 0) & (net >= z * np.sqrt(np.maximum(changed, 1))))
    if not len(ok):
        return (math.inf, 0, 0)
    i = ok[net[ok] == net[ok].max()][-1]  # the last in descending gain: the smallest margin
    # m just below the observed gain, so the query with that gain switches (gain > margin)
    return (float(np.nextafter(gain[last[i]], -math.inf)), int(net[i]), int(changed[i]))


def choose_min_posterior(post_sel, y_sel, target_precision: float) -> float:
    """Lowest threshold t with precision(posterior >= t) >= target among the selections; 1.0 if
    none."""
    ps = np.asarray(post_sel, float)
    ys = np.asarray(y_sel, bool)
    order = np.argsort(-ps, kind="stable")
    ps, ys = ps[order], ys[order]
    last = _tie_group_ends(ps)
    n_acc, tp = last + 1, np.cumsum(ys)[last]
    ok = np.flatnonzero(tp >= target_precision * n_acc)
    return float(ps[last[ok[-1]]]) if len(ok) else 1.0


#: Learn-then-Test's thresholds on the calibrated posterior, fixed before any data is seen.
LTT_GRID = tuple(round(1.0 - i / 100.0, 2) for i in range(1, 100))  # 0.99, 0.98, ..., 0.01


def _logit(p):
    p = np.clip(np.asarray(p, float), 1e-12, 1 - 1e-12)
    return np.log(p) - np.log1p(-p)


def platt(p, ab) -> np.ndarray:
    """``sigmoid(a logit(p) + b)`` for ``ab = (a, b)``; ``p`` itself for None."""
    if ab is None:
        return np.asarray(p, float)
    a, b = ab
    return _sigmoid(a * _logit(p) + b)


def fit_platt(p, y) -> list:
    """Platt's ``(a, b)`` (maximum likelihood of ``y`` given ``sigmoid(a logit(p) + b)``), with
    ``a >= 0`` so the map keeps the order of ``p`` (a negative slope would mean the posterior
    carries no information here: then ``a = 0``, every selection gets the base rate)."""
    y = np.asarray(y, float)
    if not len(y) or y.min() == y.max():
        return [0.0, float(_logit(np.clip(y.mean() if len(y) else 0.5, 1e-3, 1 - 1e-3)))]
    coef, b = logistic_fit(_logit(p)[:, None], y, ridge=0.0)
    if coef[0] < 0:
        return [0.0, float(_logit(y.mean()))]
    return [float(coef[0]), float(b)]


def binomial_pvalue(errors: int, n: int, target_precision: float) -> float:
    """P(X <= errors) for X ~ Binomial(n, 1 - target): the p-value of "the precision of these
    ``n`` accepted selections' population is below ``target_precision``" (1 for n = 0)."""
    from scipy.stats import binom

    return 1.0 if n <= 0 else float(binom.cdf(errors, n, 1.0 - target_precision))


def ltt_sequence(target_precision: float, grid=LTT_GRID) -> list:
    """The order of the hypotheses: the grid's thresholds <= the target, descending (fixed by the
    target alone, before any data)."""
    return sorted((t for t in grid if t <= target_precision + 1e-12), reverse=True)


def ltt_min_posterior(post_sel, y_sel, target_precision: float, delta: float, grid=LTT_GRID) -> tuple:
    """The module docstring's Learn-then-Test threshold: ``(threshold, rejected thresholds)``
    by fixed-sequence testing along :func:`ltt_sequence` at level ``delta`` (FWER <= delta: each
    hypothesis is tested only if all before it were rejected)."""
    ps, ys = np.asarray(post_sel, float), np.asarray(y_sel, bool)
    rejected = []
    for t in ltt_sequence(target_precision, grid):
        acc = ps >= t
        n = int(acc.sum())
        if binomial_pvalue(n - int(ys[acc].sum()), n, target_precision) > delta:
            break
        rejected.append(t)
    return (min(rejected) if rejected else math.inf), rejected


def bin_of(p, bins: int = 10) -> np.ndarray:
    """(n,) int: the equal-width bin of each ``p`` in [0, 1] (the last bin closed at 1), the bins of
    :func:`reliability`, :func:`ece` and :func:`ece_chance`."""
    return np.minimum((np.asarray(p, float) * bins).astype(int), bins - 1)


def ece(p, y, bins: int = 10) -> float:
    """Expected calibration error: the ``bins`` equal-width bins of ``p`` in [0, 1], each bin's
    |mean p - mean y| weighted by its share of the rows (NaN without rows)."""
    p, y = np.asarray(p, float), np.asarray(y, float)
    if not len(p):
        return float("nan")
    rows = reliability(p, y, bins)
    return float(sum(r["n"] * abs(r["mean_p"] - r["right"]) for r in rows) / len(p))


#: draws of :func:`ece_chance` (seeded: a report is reproducible); its p-value's resolution is 1 / (1 + draws)
CHANCE_DRAWS = 2000


def ece_chance(p, y, bins: int = 10, draws: int = CHANCE_DRAWS, seed: int = 0) -> tuple:
    """How much of :func:`ece` is chance: ``(median, p_value)`` of the ECE a *calibrated*
    posterior shows on these rows, each outcome drawn ``y_i ~ Bernoulli(p_i)`` ``draws`` times.

    ECE is biased upwards and noisy on few rows: a bin of n rows at posterior p is off by
    ~sqrt(2 / pi) sqrt(p (1 - p) / n) by chance alone, so ~100 selections of a perfectly calibrated
    posterior score 0.03-0.09 (more the more bins they fill), and an ECE says little without
    this yardstick. ``p_value``: ``(1 + #draws with ECE >= the observed) /
    (1 + draws)``, the Monte-Carlo test of "these posteriors are calibrated" (small: the observed
    miscalibration is more than chance). Per draw the ECE is ``sum_b |sum_{i in b} (p_i - y_i)| /
    n``, the same bins as :func:`ece`, each draw's sums and the observed ones by the same numpy
    reduction (no BLAS, whose kernels differ between rows and CPUs), so a draw equal to the
    outcomes ties the observed ECE exactly. NaN, NaN without rows."""
    p, y = np.asarray(p, float), np.asarray(y, float)
    if not len(p):
        return float("nan"), float("nan")
    k = bin_of(p, bins)
    order = np.argsort(k, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(k[order]) != 0])  # each non-empty bin's first row

    def per_row(outcomes):  # (m, n) -> (m,) the ECE of each row: one numpy reduction per bin and row, no BLAS
        d = (p - outcomes)[:, order]
        return np.abs(np.add.reduceat(d, starts, axis=1)).sum(axis=1) / len(p)

    sim = np.random.default_rng(seed).random((draws, len(p))) < p  # (draws, n) calibrated outcomes
    null = per_row(sim)
    obs = per_row(y[None, :].astype(bool))[0]  # the draws' arithmetic: a draw equal to y ties exactly
    return float(np.median(null)), float((1 + np.count_nonzero(null >= obs)) / (1 + draws))


def brier(p, y) -> float:
    """Mean squared difference of ``p`` and the 0/1 outcome ``y`` (NaN without rows)."""
    p, y = np.asarray(p, float), np.asarray(y, float)
    return float(np.mean((p - y) ** 2)) if len(p) else float("nan")


def reliability(p, y, bins: int = 10) -> list:
    """The reliability diagram's bins: ``[{"lo", "hi", "n", "mean_p", "right"}]`` for each
    non-empty equal-width bin of ``p`` in [0, 1] (the last bin closed at 1)."""
    p, y = np.asarray(p, float), np.asarray(y, float)
    k = bin_of(p, bins)
    out = []
    for b in range(bins):
        m = k == b
        if m.any():
            out.append({"lo": b / bins, "hi": (b + 1) / bins, "n": int(m.sum()), "mean_p": float(p[m].mean()),
                        "right": float(y[m].mean())})
    return out


def fit(X, y, query_ids, rank, *, features=None, folds: int = 5, ridge: float = 1e-3, z: float = 2.0,
        target_precision: float = 0.9, radius_m: float = 5.0, tau: float = 0.0, groups=None,
        delta: float = 0.1, form: str = FORMS[0]) -> RerankModel:
    """Fit the posterior on a labelled candidate table and calibrate its decision settings.

    X: (N, F) features (``features`` names, default MODEL_FEATURES' order); y: (N,) 1 iff the
    candidate's tile is the positive; query_ids, rank: (N,). Rows of one query must be
    contiguous or not, either works. ``groups`` (N,): the calibration city of each row; with
    two or more, the folds are the cities (each city's posteriors from a model fitted on the
    others: what a new city gets), else ``folds`` splits by query. ``delta``: Learn-then-Test's
    error level for ``min_posterior`` (module docstring). ``form``: the posterior's form
    (:data:`FORMS`)."""
    import pandas as pd

    check_form(form)  # before the folds' fits
    features = list(features or MODEL_FEATURES)
    X, y = np.asarray(X, float), np.asarray(y, bool)
    q, _ = pd.factorize(np.asarray(query_ids), sort=False)
    r1 = np.asarray(rank, float) == 1
    city, cities = (pd.factorize(np.asarray(groups, dtype=object), sort=True) if groups is not None
                    else (np.zeros(len(y), int), [None]))
    by_city = len(cities) >= 2
    fold, folds = (city, len(cities)) if by_city else (fold_of(query_ids, folds), folds)
    oof = np.empty(len(y))
    for f in range(folds):
        tr, te = fold != f, fold == f
        if not te.any():
            continue
        mean, scale = standardise(X[tr])
        coef, b = form_fit(form, (X[tr] - mean) / scale, y[tr], q[tr], ridge=ridge)
        oof[te] = form_posterior(form, (X[te] - mean) / scale, coef, b, q[te])
    margin, net, changed = choose_margin(oof, q, r1, y, z=z)
    sel = pick(oof, q, r1, margin)
    cal = fit_platt(oof[sel], y[sel])
    post = platt(oof[sel], cal)  # the selections' calibrated out-of-fold posteriors
    min_post, rejected = ltt_min_posterior(post, y[sel], target_precision, delta)
    point = choose_min_posterior(post, y[sel], target_precision)
    mean, scale = standardise(X)
    coef, b = form_fit(form, (X - mean) / scale, y, q, ridge=ridge)
    Q = int(q.max()) + 1 if len(q) else 0
    r1_rows = pick(oof, q, r1, math.inf)
    acc = post >= min_post
    summary = {"queries": Q, "candidates": int(len(y)), "positives": int(y.sum()), "folds": folds, "ridge": ridge,
               "form": form,
               "folds_by": "city" if by_city else "query", "z": z, "target_precision": target_precision,
               "delta": delta, "oof_R@1": 100.0 * float(y[r1_rows].mean()) if Q else 0.0,
               "oof_SR@1": 100.0 * float(y[sel].mean()) if Q else 0.0,
               "oof_changed": int((sel != r1_rows).sum()), "oof_net_gain": net, "oof_decisive_changes": changed,
               "oof_accepted": int(acc.sum()),
               "oof_accepted_precision": 100.0 * float(y[sel][acc].mean()) if acc.any() else None,
               "point_min_posterior": point, "ltt_rejected": len(rejected),
               "oof_ece_raw": ece(oof[sel], y[sel]), "oof_ece": ece(post, y[sel]),
               "oof_ece_chance": ece_chance(post, y[sel])[0],
               "oof_brier_raw": brier(oof[sel], y[sel]), "oof_brier": brier(post, y[sel])}
    if by_city:  # what each held-out city got: the spread a new city may see
        sc = city[sel]
        summary["cities"] = {str(c): {"queries": int((sc == i).sum()),
                                      "SR@1": 100.0 * float(y[sel][sc == i].mean()),
                                      "accepted": int((acc & (sc == i)).sum()),
                                      "precision": (100.0 * float(y[sel][acc & (sc == i)].mean())
                                                    if (acc & (sc == i)).any() else None)}
                             for i, c in enumerate(cities)}
    return RerankModel(features=features, coef=[float(c) for c in coef], intercept=b, mean=[float(v) for v in mean],
                       scale=[float(v) for v in scale], margin=margin, min_posterior=min_post, radius_m=radius_m,
                       tau=tau, summary=summary, calibration=cal, form=form)
