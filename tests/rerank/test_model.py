"""The re-ranking posterior: recovery of a known generating model, the never-worse margin, the
acceptance threshold, and the JSON (round trip, refusal of other features)."""

import json
import math

import numpy as np
import pytest

from slicecli.errors import SlicecliError
from slicecli.rerank.features import MODEL_FEATURES
from slicecli.rerank.model import (RerankModel, choose_min_posterior, fit, listwise_fit, listwise_posterior,
                                   logistic_fit, pick)

FEATS = list(MODEL_FEATURES)


def _known(n_queries, k=5, seed=0):
    """Candidates whose label is drawn from a known logistic model over standard-normal features."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n_queries * k, len(FEATS)))
    beta = np.linspace(-1.5, 1.5, len(FEATS))
    t = X @ beta - 1.0
    y = rng.random(len(t)) < 1.0 / (1.0 + np.exp(-t))
    qid = np.repeat([f"q{i}" for i in range(n_queries)], k)
    rank = np.tile(np.arange(1, k + 1), n_queries)
    return X, y, qid, rank, t


def test_fit_recovers_the_ranking_of_a_known_generating_model():
    """On 6,000 candidates drawn from a known logistic model, the fitted posterior orders the
    candidates of a fresh table as the true model does (rank correlation of the linear predictors
    > 0.99; the same most probable candidate for >= 95 % of queries) and every coefficient lies
    within 6 standard errors (~0.05 each on the standardised scale) of the truth."""
    X, y, qid, rank, _ = _known(1200)
    m = fit(X, y, qid, rank, features=FEATS, form="logistic")
    Xt, _, qt, _, tt = _known(1000, seed=1)
    lin = np.log(m.posterior(Xt)) - np.log1p(-m.posterior(Xt))
    rk = lambda v: np.argsort(np.argsort(v))  # noqa: E731
    assert np.corrcoef(rk(lin), rk(tt))[0, 1] > 0.99, "the fitted model ranks candidates unlike the generating one"
    agree = (lin.reshape(-1, 5).argmax(1) == tt.reshape(-1, 5).argmax(1)).mean()
    assert agree >= 0.95, f"most probable candidate differs from the truth's for {100 * (1 - agree):.1f} % of queries"
    beta = np.linspace(-1.5, 1.5, len(FEATS)) * np.asarray(m.scale)  # on the standardised scale
    assert np.max(np.abs(np.asarray(m.coef) - beta)) < 0.3, (m.coef, beta)


def test_pick_keeps_rank1_unless_another_is_more_probable_by_the_margin():
    post = np.array([0.5, 0.7, 0.2, 0.6, 0.61, 0.3])
    q = np.array([0, 0, 0, 1, 1, 1])
    r1 = np.array([True, False, False, True, False, False])
    assert pick(post, q, r1, math.inf).tolist() == [0, 3]
    assert pick(post, q, r1, 0.1).tolist() == [1, 3], "0.7 beats 0.5 by 0.2 > 0.1; 0.61 beats 0.6 by only 0.01"
    assert pick(post, q, r1, 0.0).tolist() == [1, 4]
    assert pick(post, q, r1, 0.2).tolist() == [0, 3], "0.7 - 0.5 is not more than a 0.2 margin"


def test_min_posterior_is_the_lowest_threshold_reaching_the_precision():
    post = np.array([0.9, 0.8, 0.7, 0.6, 0.5, 0.4])
    y = np.array([True, True, True, False, True, False])
    assert choose_min_posterior(post, y, 0.8) == 0.5  # 4 of 5 right at 0.5; 4 of 6 at 0.4
    assert choose_min_posterior(post, y, 1.0) == 0.7
    assert choose_min_posterior(post, ~y, 0.9) == 1.0, "no threshold reaches the target: accept nothing"


def _known_lists(n_queries, k=5, seed=0, beta_scale=1.5, intercept=-1.0):
    """Lists drawn from a known listwise model: per query one choice among its k candidates and
    "none" (utility 0), P_i = exp(u_i) / (1 + sum_j exp(u_j)), u = X beta + intercept."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n_queries * k, len(FEATS)))
    beta = np.linspace(-beta_scale, beta_scale, len(FEATS))
    u = (X @ beta + intercept).reshape(n_queries, k)
    p = np.c_[np.exp(u), np.ones(n_queries)]
    p /= p.sum(axis=1, keepdims=True)
    choice = (rng.random(n_queries)[:, None] > np.cumsum(p, axis=1)).sum(axis=1)  # k = none
    y = (choice[:, None] == np.arange(k)[None, :]).ravel()
    qid = np.repeat([f"q{i}" for i in range(n_queries)], k)
    rank = np.tile(np.arange(1, k + 1), n_queries)
    return X, y, qid, rank, beta, u.ravel()


def test_listwise_posterior_is_the_closed_form_softmax_with_a_none_option():
    """Two lists: u = (0, ln 2) -> P = (1/4, 2/4) (1 + 1 + 2 = 4); u = (ln 3,) -> 3/4. Huge
    utilities must not overflow (the shift): u = (1000, 1000) -> 1/2 each (the none option's
    e^-1000 vanishes)."""
    u = np.array([0.0, np.log(2.0), np.log(3.0), 1000.0, 1000.0])
    q = np.array([0, 0, 1, 2, 2])
    p = listwise_posterior(u, q)
    want = np.array([0.25, 0.5, 0.75, 0.5, 0.5])
    # a few roundings of exp/log/divide per value: 8 ulps of 1 is far below a wrong formula's error
    assert np.allclose(p, want, rtol=0, atol=8 * np.finfo(float).eps), p
    assert np.all(np.isfinite(p))


def test_listwise_fit_recovers_a_known_listwise_model_and_beats_the_logistic_at_selection():
    """6,000 candidates in 1,200 lists drawn from a known listwise model: the fit's coefficients
    lie within 0.3 (~6 standard errors) of the truth on the standardised scale, and its posterior
    on fresh lists picks the true model's most probable candidate for >= 95 % of them. The
    per-candidate logistic, fitted on the same lists, is not the model that made them: its
    coefficients are shrunk (a list's candidates compete, the logistic does not see it), which
    the listwise fit must not be."""
    X, y, qid, rank, beta, _ = _known_lists(1200)
    m = fit(X, y, qid, rank, features=FEATS, form="listwise")
    assert m.form == "listwise"
    b_std = beta * np.asarray(m.scale)
    assert np.max(np.abs(np.asarray(m.coef) - b_std)) < 0.3, (m.coef, b_std)
    Xt, _, qt, _, _, ut = _known_lists(1000, seed=1)
    q = np.repeat(np.arange(1000), 5)
    p = m.posterior(Xt, q)
    agree = (p.reshape(-1, 5).argmax(1) == ut.reshape(-1, 5).argmax(1)).mean()
    assert agree >= 0.95, f"most probable candidate differs from the truth's for {100 * (1 - agree):.1f} % of lists"
    sums = p.reshape(-1, 5).sum(1)
    assert np.all(sums < 1.0), "a list's posteriors are one choice's: they sum to at most 1 (none takes the rest)"
    mean, scale = X.mean(0), X.std(0)
    c_log, _ = logistic_fit((X - mean) / scale, y)
    assert np.max(np.abs(c_log - b_std)) > 0.3, "the logistic should not recover a listwise model: the test would not tell them apart"


def test_listwise_fit_matches_the_logistic_where_every_list_has_one_candidate():
    """With one candidate per list the listwise likelihood is the logistic's
    (P = e^u / (1 + e^u) = sigmoid(u)): both fits must give the same coefficients (to the Newton
    tolerance, 1e-8) -- a wrong gradient or Hessian term for the list sums would not."""
    X, y, _, _, _ = _known(600, k=1)
    q = np.arange(len(y))
    c1, b1 = listwise_fit(X, y, q)
    c2, b2 = logistic_fit(X, y)
    assert np.allclose(c1, c2, atol=1e-8) and abs(b1 - b2) < 1e-8, (c1 - c2, b1 - b2)


def test_a_list_with_two_positives_counts_as_two_draws_from_it():
    """A list with c positives is c draws from the same list (log-likelihood sum_i y_i u_i -
    c log(1 + sum e^u)): the fit on lists with two positives equals the fit on the same lists
    written twice with one positive each (no ridge, which would scale with the row count)."""
    X, y, _, _, _, _ = _known_lists(400, seed=3)
    y = y.reshape(400, 5).copy()
    two = np.flatnonzero(y.any(1))[:60]  # 60 lists get a second positive: the first free column
    second = np.argmin(y[two], axis=1)
    y[two, second] = True
    q = np.repeat(np.arange(400), 5)
    c1, b1 = listwise_fit(X, y.ravel(), q, ridge=0.0)
    y_a = y.copy()
    y_a[two, second] = False  # the first positive's draw ...
    y_b = np.zeros_like(y)
    y_b[two, second] = True  # ... and the second's, as a copy of those lists
    rows = (two[:, None] * 5 + np.arange(5)).ravel()
    X2 = np.r_[X, X[rows]]
    y2 = np.r_[y_a.ravel(), y_b[two].ravel()]
    q2 = np.r_[q, np.repeat(400 + np.arange(len(two)), 5)]
    c2, b2 = listwise_fit(X2, y2, q2, ridge=0.0)
    assert np.allclose(c1, c2, atol=1e-8) and abs(b1 - b2) < 1e-8, (c1 - c2, b1 - b2)


def test_json_round_trip_and_refusal_of_other_features(tmp_path):
    X, y, qid, rank, _ = _known(100)
    m = fit(X, y, qid, rank, features=FEATS)
    assert m.form == "listwise", "fit's default form"
    m.margin = math.inf
    p = m.save(tmp_path / "rerank.json")
    back = RerankModel.load(p)
    assert back == m and back.margin == math.inf
    q = np.repeat(np.arange(100), 5)
    assert np.array_equal(back.posterior(X, q), m.posterior(X, q)), "posteriors must read back bit for bit"
    with pytest.raises(ValueError, match="needs each row's query"):
        m.posterior(X)
    d = json.loads(p.read_text())
    del d["form"]  # a model written before the listwise form: a per-candidate logistic
    (tmp_path / "before.json").write_text(json.dumps(d))
    old = RerankModel.load(tmp_path / "before.json")
    assert old.form == "logistic"
    z = (X - np.asarray(m.mean)) / np.asarray(m.scale) @ np.asarray(m.coef) + m.intercept
    assert np.array_equal(old.posterior(X), 0.5 * (1 + np.tanh(0.5 * z)))
    d["form"] = "softmax"
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(SlicecliError, match="not a re-ranking model.*form must be one of") as e:
        RerankModel.load(tmp_path / "bad.json")
    assert "\n" not in str(e.value)
    d = json.loads(p.read_text())
    d["features"] = FEATS[:-1] + ["heading_spread"]
    (tmp_path / "other.json").write_text(json.dumps(d))
    with pytest.raises(SlicecliError, match="fitted on other features.*heading_spread") as e:
        RerankModel.load(tmp_path / "other.json")
    assert "\n" not in str(e.value)
    d = json.loads(p.read_text())
    d["fingerprint"] = "0" * 16  # same names, other definitions (an older FEATURES_VERSION)
    (tmp_path / "old.json").write_text(json.dumps(d))
    with pytest.raises(SlicecliError, match="fingerprint differs"):
        RerankModel.load(tmp_path / "old.json")
    (tmp_path / "null.json").write_text('{"x1": 1}')
    with pytest.raises(SlicecliError, match="not a re-ranking model"):
        RerankModel.load(tmp_path / "null.json")
