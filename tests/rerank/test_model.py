"""The re-ranking posterior: recovery of a known generating model, the never-worse margin, the
acceptance threshold, and the JSON (round trip, refusal of other features)."""

import json
import math

import numpy as np
import pytest

from slicecli.errors import SlicecliError
from slicecli.rerank.features import MODEL_FEATURES
from slicecli.rerank.model import RerankModel, choose_min_posterior, fit, pick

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
    m = fit(X, y, qid, rank, features=FEATS)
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


def test_json_round_trip_and_refusal_of_other_features(tmp_path):
    X, y, qid, rank, _ = _known(100)
    m = fit(X, y, qid, rank, features=FEATS)
    m.margin = math.inf
    p = m.save(tmp_path / "rerank.json")
    back = RerankModel.load(p)
    assert back == m and back.margin == math.inf
    assert np.array_equal(back.posterior(X), m.posterior(X)), "posteriors must read back bit for bit"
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
