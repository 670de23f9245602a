"""The re-ranker's calibration (issue 31): the estimator's evidence in closed form, Platt's map,
ECE / Brier / the reliability bins, Learn-then-Test's precision promise (it holds in >= 1 - delta
of seeded draws, and breaks when the calibration set is shifted), folds by city."""

import math

import numpy as np
import pandas as pd
import pytest

from slicecli.geo import local_to_latlon
from slicecli.rerank.features import SINGLE_DIST_CAP_M, candidate_features, slice_score_mean
from slicecli.rerank.model import (CHANCE_DRAWS, LTT_GRID, binomial_pvalue, brier, ece, ece_chance, fit, fit_platt,
                                   ltt_min_posterior, platt, reliability)


def test_single_shot_and_slice_score_features_in_closed_form():
    """Two candidates of one query: the single shot 3 m east / 500 m north of the fused pose
    (capped at 200 m), scores 0.8 / 0.5, mean slice scores 0.7 / 0.4 (a NaN slice ignored)."""
    lat, lon = local_to_latlon(np.array([0.0, 40.0]), np.array([0.0, 0.0]), 41.88, -87.63)
    slat, slon = local_to_latlon(np.array([3.0, 40.0]), np.array([0.0, 500.0]), 41.88, -87.63)
    df = pd.DataFrame({"query_id": "q", "rank": [1, 2], "lg_nfa": [-3.0, 1.0], "n_inliers": [8, 2],
                       "x": [320.0, 320.0], "y": [320.0, 320.0], "lat": lat, "lon": lon, "single_lat": slat,
                       "single_lon": slon, "single_score": [0.8, 0.5],
                       "slice_score_mean": slice_score_mean([[0.6, 0.8, np.nan], [0.4, 0.4, 0.4]])})
    ev = candidate_features(df, tile_size=640, n_slices=12)
    np.testing.assert_allclose(ev["single_log_dist"], [math.log1p(3.0), math.log1p(SINGLE_DIST_CAP_M)], rtol=1e-6)
    np.testing.assert_allclose(ev["single_score_gap"], [0.0, 0.3], atol=1e-12)
    np.testing.assert_allclose(ev["slice_score_mean"], [0.7, 0.4], atol=1e-12)
    np.testing.assert_allclose(ev["slice_score_gap"], [0.0, 0.3], atol=1e-12)
    # without the sidecars' columns the features are NaN (a model is then fitted without them)
    ev = candidate_features(df.drop(columns=["single_lat", "single_lon", "single_score", "slice_score_mean"]),
                            tile_size=640, n_slices=12)
    assert ev[["single_log_dist", "single_score", "single_score_gap", "slice_score_mean"]].isna().all().all()
    assert np.isnan(slice_score_mean([[np.nan, np.nan]]))[0]


def test_ece_brier_and_reliability_in_closed_form():
    p = np.array([0.05, 0.15, 0.15, 0.95, 0.95, 0.95, 0.95])
    y = np.array([0, 0, 1, 1, 1, 1, 0])
    rows = reliability(p, y)
    assert [(r["lo"], r["n"]) for r in rows] == [(0.0, 1), (0.1, 2), (0.9, 4)]
    assert rows[1]["right"] == 0.5 and rows[2]["mean_p"] == pytest.approx(0.95)
    want = (1 * 0.05 + 2 * abs(0.15 - 0.5) + 4 * abs(0.95 - 0.75)) / 7
    assert ece(p, y) == pytest.approx(want, abs=1e-12)
    assert brier(p, y) == pytest.approx(np.mean((p - y) ** 2), abs=1e-15)
    assert reliability(np.array([1.0]), np.array([1]))[0]["lo"] == 0.9  # 1.0 falls in the last bin


def test_the_chance_ece_in_closed_form():
    """Four selections at posterior 0.5 (one bin): a calibrated posterior's ECE is |k/4 - 1/2|
    with k ~ Binomial(4, 1/2): 0 (6/16), 1/4 (8/16), 1/2 (2/16), so its median is 1/4 and an
    observed 4 of 4 right (ECE 1/2) has p-value 2/16, within 5 Monte-Carlo standard errors. A
    wrong median or p-value means the yardstick beside every report's ECE is wrong."""
    p = np.full(4, 0.5)
    med, pv = ece_chance(p, np.ones(4))
    se = math.sqrt(0.125 * 0.875 / CHANCE_DRAWS)
    assert med == 0.25 and abs(pv - 0.125) < 5 * se, (med, pv)
    # certain posteriors: chance gives ECE 0 exactly; the right outcomes tie every draw (p-value 1),
    # one flipped outcome beats none (the smallest p-value, 1 / (1 + draws))
    q = np.array([0.0, 1.0, 1.0, 0.0])
    assert ece_chance(q, q) == (0.0, 1.0)
    assert ece_chance(q, 1 - q) == (0.0, 1.0 / (1 + CHANCE_DRAWS))
    assert all(math.isnan(v) for v in ece_chance([], []))


def test_the_chance_ece_tests_calibration_at_its_level():
    """100 selections of a calibrated posterior spread over [0.3, 1): the p-value is uniform, so
    <= 0.1 in ~10 % of seeded datasets (200: within 4 binomial standard errors), and the chance ECE
    is ~sqrt(2 / pi) sqrt(p (1 - p) / 14) ~ 0.085 (7 bins of ~14 rows); the same posteriors 0.15 too
    confident are flagged in most datasets (162 of these 200)."""
    rng = np.random.default_rng(1)
    low, flagged = 0, 0
    for i in range(200):
        p = rng.uniform(0.3, 1.0, 100)
        y = rng.random(100) < p
        med, pv = ece_chance(p, y, draws=500, seed=i)
        low += pv <= 0.1
        assert 0.06 < med < 0.11, med
        flagged += ece_chance(p, rng.random(100) < p - 0.15, draws=500, seed=i)[1] <= 0.1
    assert abs(low / 200 - 0.1) < 4 * math.sqrt(0.1 * 0.9 / 200), low
    assert flagged > 140, flagged


def test_platt_recovers_a_known_miscalibration():
    """Outcomes drawn with P(right) = sigmoid(2 logit(p) + 0.5): the fit finds (2, 0.5) within
    ~5 standard errors (~0.06 and ~0.04 on 20,000 draws), and lowers the ECE; a posterior that
    carries no information gets a = 0 (the base rate), never a negative slope."""
    rng = np.random.default_rng(0)
    p = rng.uniform(0.05, 0.95, 20000)
    y = rng.random(len(p)) < platt(p, [2.0, 0.5])
    a, b = fit_platt(p, y)
    assert abs(a - 2.0) < 0.3 and abs(b - 0.5) < 0.2, (a, b)
    assert ece(platt(p, [a, b]), y) < 0.02 < ece(p, y)
    a, b = fit_platt(p, rng.random(len(p)) < 0.3 + 0.0 * p)
    assert a >= 0 and a < 0.2
    flipped = rng.random(len(p)) < 1 - p  # anti-informative: clamped to the base rate
    assert fit_platt(p, flipped)[0] == 0.0


def test_the_binomial_pvalue():
    assert binomial_pvalue(0, 0, 0.9) == 1.0
    assert binomial_pvalue(0, 22, 0.9) == pytest.approx(0.9 ** 22)  # 22 right of 22 at a 10 % error rate
    assert binomial_pvalue(10, 100, 0.9) > 0.5  # exactly the boundary's mean: no evidence


def _draw(rng, n, shift=0.0):
    """Selections as a re-ranker gives them: calibrated posteriors p ~ Beta(0.5, 0.5) (most near
    0 or 1), right with probability min(1, p + shift)."""
    p = rng.beta(0.5, 0.5, n)
    return p, rng.random(n) < np.minimum(1.0, p + shift)


def _true_precision(t):
    """Precision of {p >= t} for the unshifted draw: E[p | p >= t] under Beta(0.5, 0.5)."""
    from scipy.stats import beta

    tail = beta.sf(t, 0.5, 0.5)
    return 1.0 if tail <= 0 else float(beta.sf(t, 1.5, 0.5) * (0.5 / 1.0) / tail)


def test_learn_then_test_keeps_its_promise_in_at_least_1_minus_delta_of_draws():
    """200 seeded calibration draws of 400 selections each: the chosen threshold's true precision
    is >= 90 % in >= 90 % of them (delta 0.1), and the promise is not bought by accepting nothing
    (a threshold below 1 in >= 80 % of the draws, accepting ~25 % of the queries); the point
    estimate (the lowest threshold whose calibration precision reaches 90 %) breaks the promise
    in far more than 10 % of the draws."""
    from slicecli.rerank.model import choose_min_posterior

    target, delta = 0.9, 0.1
    ok_ltt, ok_point, accepting = 0, 0, 0
    for seed in range(200):
        p, y = _draw(np.random.default_rng(seed), 400)
        t, _ = ltt_min_posterior(p, y, target, delta)
        ok_ltt += _true_precision(t) >= target
        accepting += t < 1.0
        ok_point += _true_precision(choose_min_posterior(p, y, target)) >= target
    assert ok_ltt >= (1 - delta) * 200, ok_ltt
    assert accepting >= 0.8 * 200, accepting
    assert ok_point < (1 - delta) * 200, ok_point  # the guarantee is what the binomial test adds


def test_learn_then_test_breaks_when_the_calibration_set_is_shifted():
    """Calibrated on easier selections (right with p + 0.1: 'drawn like' does not hold), the
    threshold misses 90 % on the true population in far more than delta of the draws: what the
    docs warn about."""
    target, delta = 0.9, 0.1
    missed = 0
    for seed in range(200):
        p, y = _draw(np.random.default_rng(1000 + seed), 400, shift=0.1)
        t, _ = ltt_min_posterior(p, y, target, delta)
        missed += _true_precision(t) < target
    assert missed > 3 * delta * 200, missed


def test_the_sequence_is_fixed_by_the_target():
    assert LTT_GRID[0] == 0.99 and LTT_GRID[-1] == 0.01 and len(LTT_GRID) == 99
    from slicecli.rerank.model import ltt_sequence

    seq = ltt_sequence(0.9)
    assert seq[0] == 0.9 and seq[-1] == 0.01 and seq == sorted(seq, reverse=True)
    # nothing accepted at the first threshold -> nothing rejected -> accept nothing, even a
    # posterior of exactly 1.0 (a saturated Platt map reaches it): the threshold is +inf
    assert ltt_min_posterior(np.array([0.2, 0.3]), np.array([False, True]), 0.9, 0.1) == (math.inf, [])


def test_accept_nothing_survives_the_json(tmp_path):
    from slicecli.rerank import RerankModel

    m = RerankModel(features=["lg_nfa"], coef=[-1.0], intercept=0.0, mean=[0.0], scale=[1.0], min_posterior=math.inf)
    m.save(tmp_path / "m.json")
    assert '"min_posterior": null' in (tmp_path / "m.json").read_text()  # JSON has no infinity
    assert RerankModel.load(tmp_path / "m.json").min_posterior == math.inf


def test_folds_by_city_say_what_each_held_out_city_gets():
    """Two calibration cities: the folds are the cities (not query hashes), the summary gives
    each held-out city's SR@1 and acceptance, and a query id recurring in both stays two queries."""
    rng = np.random.default_rng(3)
    rows = []
    for city in ("A", "B"):
        for i in range(150):
            good = rng.random() < 0.6
            for r in range(1, 4):
                pos = good and r == 1
                rows.append({"city": city, "query_id": f"q{i}", "rank": r, "positive": pos,
                             "x1": rng.normal(2.0 if pos else 0.0), "x2": rng.normal()})
    df = pd.DataFrame(rows)
    m = fit(df[["x1", "x2"]].to_numpy(), df["positive"].to_numpy(), (df["city"] + ":" + df["query_id"]).to_numpy(),
            df["rank"].to_numpy(), features=["lg_nfa", "support"], groups=df["city"].to_numpy())
    s = m.summary
    assert s["folds_by"] == "city" and s["folds"] == 2 and s["queries"] == 300
    assert set(s["cities"]) == {"A", "B"} and all(c["queries"] == 150 for c in s["cities"].values())
    assert m.calibration is not None and m.calibration[0] > 0
    one = fit(df[["x1", "x2"]].to_numpy(), df["positive"].to_numpy(), (df["city"] + ":" + df["query_id"]).to_numpy(),
              df["rank"].to_numpy(), features=["lg_nfa", "support"])
    assert one.summary["folds_by"] == "query" and "cities" not in one.summary


def test_a_run_without_the_models_evidence_is_refused_saying_what_it_needs():
    from slicecli.errors import SlicecliError
    from slicecli.rerank import RerankModel, rerank

    lat, lon = local_to_latlon(np.array([0.0, 40.0]), np.zeros(2), 41.88, -87.63)
    df = pd.DataFrame({"query_id": "q", "ref_id": ["a", "b"], "rank": [1, 2], "lg_nfa": [-3.0, 1.0],
                       "n_inliers": [8, 2], "x": [320.0, 320.0], "y": [320.0, 320.0], "lat": lat, "lon": lon,
                       "tile_size": 640})
    m = RerankModel(features=["lg_nfa", "single_score"], coef=[-1.0, 1.0], intercept=0.0, mean=[0.0, 0.0],
                    scale=[1.0, 1.0])
    with pytest.raises(SlicecliError, match="uses single_score.*the single shot"):
        rerank(df, mode="posterior", model=m)


def test_sidecar_evidence_has_one_row_per_pair_with_shared_tiles(tmp_path):
    """Two queries sharing a tile and each with its own: three (query, ref) pairs, not the four
    of every query x every tile (a pivot over both spanned ~1e9 rows at VIGOR scale); the mean
    per-slice score skips a missing slice's NaN."""
    from slicecli.report.tables import sidecar_evidence

    rows = ["query_id,slice,x,y,heading,ref_id,score,scene_x,scene_y,slice_err_m"]
    for q, ref, scores in (("q1", "T", [0.2, 0.4]), ("q1", "A", [0.6, ""]), ("q2", "T", [0.8, 1.0])):
        rows += [f"{q},{k},1,1,0,{ref},{sc},,," for k, sc in enumerate(scores)]
    (tmp_path / "loc.poses.csv").write_text("\n".join(rows) + "\n")
    ev = sidecar_evidence(tmp_path / "loc.csv").set_index(["query_id", "ref_id"])
    assert sorted(ev.index) == [("q1", "A"), ("q1", "T"), ("q2", "T")]
    assert ev.loc[("q1", "T"), "slice_score_mean"] == pytest.approx(0.3)
    assert ev.loc[("q1", "A"), "slice_score_mean"] == 0.6 and ev["single_score"].isna().all()


def test_raw_lg_nfa_is_osa_on_the_slices_own_points(tmp_path):
    """raw_lg_nfa: OSA-CVL's lg NFA of raw_x, raw_y with the slices' headings (SPEC 4's background
    model), per pair; NaN for a pair whose raw points are missing (an estimator without them) and
    for a run whose poses have no raw columns at all."""
    from slicecli import osa
    from slicecli.report.tables import sidecar_evidence

    rng = np.random.default_rng(3)
    n = 6
    cam = np.array([50.0, 60.0])
    az = np.deg2rad(10.0 + 360.0 * np.arange(n) / n)
    good = cam + 20 * np.stack([np.sin(az), -np.cos(az)], axis=1) + rng.normal(0, 0.3, (n, 2))  # agree on cam
    bad = rng.uniform(0, 128, (n, 2))
    head = ["query_id,slice,x,y,heading,ref_id,score,scene_x,scene_y,slice_err_m,raw_x,raw_y,match_logit,match_peak"]
    rows = list(head)
    for ref, pts in (("G", good), ("B", bad)):
        rows += [f"q,{k},0,0,10,{ref},0.5,,,,{float(p[0])!r},{float(p[1])!r},0,0" for k, p in enumerate(pts)]
    rows += [f"q,{k},0,0,10,M,0.5,,,,,,," for k in range(n)]  # no raw points
    (tmp_path / "loc.poses.csv").write_text("\n".join(rows) + "\n")
    ev = sidecar_evidence(tmp_path / "loc.csv").set_index(["query_id", "ref_id"])["raw_lg_nfa"]
    for ref, pts in (("G", good), ("B", bad)):
        assert ev[("q", ref)] == osa.estimate(pts, np.full(n, 10.0)).lg_nfa
    assert ev[("q", "G")] < 0 < ev[("q", "B")], "slices that agree on a camera are meaningful, random ones not"
    assert np.isnan(ev[("q", "M")])
    (tmp_path / "loc.poses.csv").write_text("\n".join([head[0].rsplit(",raw_x", 1)[0]] +
                                                      [",".join(r.split(",")[:10]) for r in rows[1:]]) + "\n")
    assert sidecar_evidence(tmp_path / "loc.csv")["raw_lg_nfa"].isna().all()


def test_raw_lg_nfa_does_not_depend_on_how_the_pairs_are_batched():
    """The stage computes raw_lg_nfa chunk by chunk, the report over a whole run: the same bits
    either way (under the 'auto' backend a batch of >= 512 pairs would switch to numba's kernel,
    ~1e-12 away, and the re-ranker's online and offline picks could differ)."""
    from slicecli.rerank.features import raw_lg_nfa

    rng = np.random.default_rng(1)
    xy, h = rng.uniform(0, 640, (600, 12, 2)), rng.uniform(0, 30, (600, 12))
    whole = raw_lg_nfa(xy, h)
    parts = np.concatenate([raw_lg_nfa(xy[:7], h[:7]), raw_lg_nfa(xy[7:], h[7:])])
    assert np.array_equal(whole, parts)
