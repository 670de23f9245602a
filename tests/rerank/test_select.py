import math

import pandas as pd
import pytest

from slicecli.rerank import select


def table():
    return pd.DataFrame({
        "query_id": ["b", "b", "b", "a", "a", "c", "c", "d", "d"],
        "ref_id": ["t1", "t2", "t3", "u1", "u2", "v1", "v2", "w1", "w2"],
        "rank": [1, 2, 3, 1, 2, 1, 2, 1, 2],
        "lg_nfa": [0.5, -3.0, -3.0, math.inf, math.inf, -1.0, -0.5, 2.0, 0.3],
    })


def test_meaningful_rerank_picks_lowest_nfa_ties_by_rank_and_keeps_query_order():
    got = select(table())
    assert got["query_id"].tolist() == ["b", "a", "c", "d"]
    # b: -3.0 twice -> the better rank (t2); a: all inf -> rank 1; c: -1.0;
    # d: nothing meaningful (2.0, 0.3) -> the retrieval's rank 1, not the lower 0.3
    assert got["ref_id"].tolist() == ["t2", "u1", "v1", "w1"]


def test_min_mode_tau_no_rerank_and_topk():
    assert select(table(), mode="min")["ref_id"].tolist() == ["t2", "u1", "v1", "w2"]
    assert select(table(), tau=-2.0)["ref_id"].tolist() == ["t2", "u1", "v1", "w1"]
    assert select(table(), tau=-0.75)["ref_id"].tolist() == ["t2", "u1", "v1", "w1"]
    assert select(table(), rerank=False)["ref_id"].tolist() == ["t1", "u1", "v1", "w1"]
    assert select(table(), topk=1)["ref_id"].tolist() == ["t1", "u1", "v1", "w1"]
    assert select(table(), topk=2)["ref_id"].tolist() == ["t2", "u1", "v1", "w1"]
    with pytest.raises(ValueError):
        select(table(), mode="max")


# --- the posterior rule (issue 21) -------------------------------------------------------------

import numpy as np  # noqa: E402

from slicecli.geo import local_to_latlon  # noqa: E402
from slicecli.rerank import MODEL_FEATURES, RerankModel, fit, rerank  # noqa: E402
from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.rerank.features import OPTIONAL_FEATURES, candidate_features  # noqa: E402

# the evidence these hand-built tables carry: the re-ranker's own features and the GPS distance
# (no single shot, no per-slice scores)
CORE = [f for f in MODEL_FEATURES if f not in OPTIONAL_FEATURES]


def _consensus_model():
    """A posterior that trusts agreement and centrality more than a single low NFA."""
    coef = {"lg_nfa": -0.3, "accepted": 0.5, "rank1": 0.5, "log_rank": -0.2, "score_gap": 0.0,
            "inlier_share": 0.0, "support": 3.0, "centrality": -6.0, "off_centre": 0.0, "gps_km": 0.0}
    feats = CORE + ["gps_km"]
    n = len(feats)
    return RerankModel(features=feats, coef=[coef[f] for f in feats], intercept=-2.0,
                       mean=[0.0] * n, scale=[1.0] * n, margin=0.0, min_posterior=0.5)


def test_overlapping_tiles_that_agree_beat_a_lower_nfa_wrong_tile():
    """Rank 1 is a wrong tile with the lowest lg NFA (-9); ranks 2 and 3 are the positive and an
    overlapping semi-positive whose estimates agree within 1 m (one hypothesis, support 1 each).
    The NFA rule takes the wrong tile; the posterior rule takes the consensus, and within it the
    tile whose centre is nearest the estimate (the positive), and accepts it."""
    e = np.array([400.0, 0.0, 0.8])
    lat, lon = local_to_latlon(e, np.zeros(3), 41.88, -87.63)
    df = pd.DataFrame({"query_id": "q", "ref_id": ["wrong", "pos", "semi"], "rank": [1, 2, 3],
                       "lg_nfa": [-9.0, -2.0, -1.5], "n_inliers": [7, 6, 6], "x": [330.0, 330.0, 170.0],
                       "y": [300.0, 330.0, 480.0], "lat": lat, "lon": lon, "tile_size": 640})
    got = rerank(df, mode="nfa")
    assert got.loc[got["selected"], "ref_id"].tolist() == ["wrong"]
    with pytest.raises(SlicecliError, match="uses gps_km, which this run lacks"):
        rerank(df, mode="posterior", model=_consensus_model())  # no gps_dist_m column
    df["gps_dist_m"] = 0.0
    got = rerank(df, mode="posterior", model=_consensus_model())
    assert got["hypothesis"].tolist() == [1, 2, 2] and got["support"].tolist() == [0, 1, 1]
    assert got.loc[got["selected"], "ref_id"].tolist() == ["pos"], got[["ref_id", "posterior"]]
    assert got.loc[got["selected"], "rerank_accepted"].tolist() == [True]
    # without the agreement (the semi-positive's estimate 300 m away) the low NFA wins again
    lat2, lon2 = local_to_latlon(np.array([400.0, 0.0, 300.0]), np.zeros(3), 41.88, -87.63)
    got = rerank(df.assign(lat=lat2, lon=lon2), mode="posterior", model=_consensus_model())
    assert got.loc[got["selected"], "ref_id"].tolist() == ["wrong"]


def _fit_on(df):
    feats = CORE  # these runs have no GPS fix
    ev = candidate_features(df, tile_size=640, n_slices=12)
    return fit(ev[feats].to_numpy(float), df["positive"].to_numpy(bool), df["query_id"].to_numpy(),
               df["rank"].to_numpy(float), features=feats)


def test_where_nfa_carries_no_information_the_posterior_keeps_rank1(loc_table):
    """Calibrated on a run whose lg NFA, inliers, estimates and centrality are noise, the margin
    is +inf, so on another such run every selection is the rank-1 tile: SR@1 == R@1 exactly."""
    model = _fit_on(loc_table(400, seed=1))
    assert model.margin == math.inf, f"a margin of {model.margin} on noise: the sign test let chance through"
    test = loc_table(300, seed=2)
    got = rerank(test, mode="posterior", model=model)
    sel = got[got["selected"]]
    assert (sel["rank"] == 1).all()
    r1 = test[test["rank"] == 1]["positive"].mean()
    assert sel["positive"].mean() == r1


def test_where_nfa_is_informative_the_posterior_raises_sr1(loc_table):
    """Calibrated on a run where the positive's lg NFA is lower, the re-ranker leaves rank 1 for
    better candidates and its SR@1 on another run exceeds R@1 (and the NFA rule's)."""
    model = _fit_on(loc_table(400, seed=3, nfa_informative=True))
    assert math.isfinite(model.margin)
    test = loc_table(300, seed=4, nfa_informative=True)
    sel = rerank(test, mode="posterior", model=model).query("selected")
    r1 = test[test["rank"] == 1]["positive"].mean()
    assert sel["positive"].mean() > r1 + 0.05, (sel["positive"].mean(), r1)


def test_quarter_support_carries_the_neighbours_evidence_to_the_positive():
    """Rank 1 and 2 are a semi-positive (accepted, lg NFA -6) and the positive (not accepted,
    lg NFA 0.5); both put the camera 5 m east / 3 m south of the positive's centre. Only the
    positive's central quarter holds the semi-positive's estimate, so a model that weighs
    quarter_support selects the positive (the one SR@1 counts right); the same run without the
    tiles' m/px is refused in one line, not scored with a made-up value."""
    cam = np.array([5.0, -3.0])
    centres = np.array([[32.0, 0.0], [0.0, 0.0]])  # east, north (m): the semi-positive one stride east
    lat, lon = local_to_latlon(np.full(2, cam[0]), np.full(2, cam[1]), 41.88, -87.63)
    df = pd.DataFrame({"query_id": "q", "ref_id": ["semi", "pos"], "rank": [1, 2], "lg_nfa": [-6.0, 0.5],
                       "n_inliers": [8, 5], "x": 320.0 + (cam[0] - centres[:, 0]) / 0.1,
                       "y": 320.0 - (cam[1] - centres[:, 1]) / 0.1, "lat": lat, "lon": lon, "tile_size": 640})
    feats = CORE + ["quarter_support"]
    coef = {f: 0.0 for f in feats} | {"lg_nfa": -0.2, "quarter_support": 3.0}
    m = RerankModel(features=feats, coef=[coef[f] for f in feats], intercept=-1.0, mean=[0.0] * len(feats),
                    scale=[1.0] * len(feats), margin=0.0, min_posterior=0.5)
    assert candidate_features(df, tile_size=640, n_slices=12, mpp=0.1)["quarter_support"].tolist() == [0.0, 1.0]
    got = rerank(df, mode="posterior", model=m, mpp=0.1)
    assert got.loc[got["selected"], "ref_id"].tolist() == ["pos"], got[["ref_id", "posterior"]]
    assert rerank(df, mode="nfa").loc[lambda g: g["selected"], "ref_id"].tolist() == ["semi"]
    with pytest.raises(SlicecliError, match="uses quarter_support, which this run lacks.*meters_per_pixel"):
        rerank(df, mode="posterior", model=m)
