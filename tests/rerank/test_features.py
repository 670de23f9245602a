"""World-coordinate evidence: closed-form centrality and off-centre flag, agreement radius, hypotheses and support."""

import numpy as np
import pandas as pd
from hypothesis import given, settings, strategies as st

from slicecli.geo import local_to_latlon
from slicecli.rerank.features import agreement, candidate_features, centrality, off_centre, quarter_support

LAT0, LON0 = 41.88, -87.63


def test_centrality_is_distance_from_the_tile_centre_in_tile_units():
    got = centrality([320, 640, 0, 320 + 64], [320, 320, 0, 320 - 48], 640)
    # centre 0; an edge's midpoint 1/2; a corner sqrt(2)/2; a 3-4-5 offset of 80 px = 1/8
    np.testing.assert_allclose(got, [0.0, 0.5, np.sqrt(2) / 2, 0.125], rtol=0, atol=1e-15)


@settings(max_examples=30, deadline=None)
@given(st.floats(0, 1000), st.floats(0, 1000), st.integers(1, 2048))
def test_centrality_is_scale_free(x, y, s):
    """Scaling the tile and the estimate together leaves the centrality unchanged."""
    a = centrality(x, y, s)
    b = centrality(2 * x, 2 * y, 2 * s)
    assert abs(a - b) <= 1e-12 * max(1.0, a), "centrality must be in tile units, not px"


def test_off_centre_is_the_central_quarter_square_not_the_circle():
    """The positive's rule is a square (|dx|, |dy| <= S/4): (480, 320) is on its edge (inside),
    (481, 320) just out; (470, 470) is inside the square though 0.33 tile from the centre
    (beyond the inscribed circle's 0.25), and (481, 481) is out; NaN stays NaN."""
    got = off_centre([480, 481, 470, 320, 481, 160, np.nan], [320, 320, 470, 159, 481, 160, 320], 640)
    np.testing.assert_array_equal(got, [0.0, 1.0, 0.0, 1.0, 1.0, 0.0, np.nan])
    assert centrality(470, 470, 640) > 0.25, "the example must lie outside the round quarter"


@settings(max_examples=30, deadline=None)
@given(st.integers(-800, 8800), st.integers(-800, 8800), st.integers(1, 2048))
def test_off_centre_is_scale_free_and_symmetric(x8, y8, s):
    """Eighths of a pixel, so every mirrored coordinate is exact and a point on the square's edge
    stays on it. The flag is in tile units (scaling tile and estimate by 2 keeps it) and the square is
    symmetric under mirroring about the centre and swapping the axes."""
    x, y = x8 / 8, y8 / 8
    a = off_centre(x, y, s)
    assert a == off_centre(2 * x, 2 * y, 2 * s), "off_centre must be in tile units, not px"
    assert a == off_centre(s - x, s - y, s) == off_centre(y, x, s), "the central quarter is a centred square"


def _grid_run(accepted=(True, True, True, True, True)):
    """One query on VIGOR's grid (640-px tiles at 0.1 m/px, stride 32 m): the camera P stands 5 m
    east and 3 m south of the positive's centre (in its central quarter, half side 16 m), so it
    lies in the tiles one stride east, south and south-east too, off their quarters (27, 29 m
    from their centres). Every one of these four localizes P exactly; the fifth, a wrong tile
    400 m away, puts the camera at its own centre. Estimates are px in each tile's own frame."""
    centres = np.array([[0.0, 0.0], [32.0, 0.0], [0.0, -32.0], [32.0, -32.0], [400.0, 0.0]])  # east, north (m)
    cam = np.array([5.0, -3.0])
    est = np.vstack([np.repeat(cam[None], 4, axis=0), centres[4:]])
    x = 320.0 + (est[:, 0] - centres[:, 0]) / 0.1
    y = 320.0 - (est[:, 1] - centres[:, 1]) / 0.1  # rows run south
    lat, lon = local_to_latlon(est[:, 0], est[:, 1], LAT0, LON0)
    return pd.DataFrame({"query_id": "q", "rank": [2, 1, 3, 4, 5], "lg_nfa": [-3.0 if a else 1.0 for a in accepted],
                         "n_inliers": 6, "x": x, "y": y, "lat": lat, "lon": lon})


def test_quarter_support_counts_the_neighbours_estimates_in_the_positives_quarter():
    """The positive's quarter holds its three accepted neighbours' estimates (3); no neighbour's
    quarter holds anyone's (0), and the wrong tile's quarter holds nobody's but its own (0). A
    rejected positive keeps its support (its neighbours' evidence is what it is for), a rejected
    neighbour is no longer counted, and without the m/px the feature is unknown (NaN)."""
    f = candidate_features(_grid_run(), tile_size=640, n_slices=12, mpp=0.1)
    assert f["quarter_support"].tolist() == [3.0, 0.0, 0.0, 0.0, 0.0]
    assert f["off_centre"].tolist() == [0.0, 1.0, 1.0, 1.0, 0.0], "the example's geometry is not VIGOR's grid"
    f = candidate_features(_grid_run((False, True, False, True, True)), tile_size=640, n_slices=12, mpp=0.1)
    assert f["quarter_support"].tolist() == [2.0, 0.0, 0.0, 0.0, 0.0]
    assert np.isnan(candidate_features(_grid_run(), tile_size=640, n_slices=12)["quarter_support"]).all()


def test_quarter_support_edge_is_inside_and_padding_is_not_counted():
    """A neighbour 16 m east of candidate 0's centre lies on its quarter's edge (S/4 = 160 px at
    0.1 m/px): counted, as off_centre counts the edge inside; 16.1 m: not; a padding slot that
    sits at the centre is never counted. Candidate 0 is at its centre; east/north in metres."""
    x, y = np.array([[320.0, 0.0, 0.0, 320.0]]), np.array([[320.0, 0.0, 0.0, 320.0]])
    east, north = np.array([[0.0, 16.0, 16.1, 0.0]]), np.zeros((1, 4))
    ok = np.array([[True, True, True, False]])
    got = quarter_support(x, y, east, north, ok, ok, 640.0, 0.1)
    assert got[0, 0] == 1.0, got
    # north is -y: candidate 0 puts the camera 1 m north of its centre (y = 310 px); a neighbour
    # 16.5 m south of that lies 15.5 m south of the centre (inside), one 15.5 m north 16.5 m
    # north of it (outside). With the rows' direction flipped the two would swap.
    y0 = np.array([[310.0, 0.0]])
    two = np.array([[True, True]])
    for north_m, want in ((-16.5, 1.0), (15.5, 0.0)):
        got = quarter_support(x[:, :2], y0, np.zeros((1, 2)), np.array([[0.0, north_m]]), two, two, 640.0, 0.1)
        assert got[0, 0] == want, (north_m, got)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 640), st.floats(0, 640), st.floats(-60, 60), st.floats(-60, 60),
                          st.booleans()), min_size=1, max_size=6), st.sampled_from([0.05, 0.1, 0.125]))
def test_quarter_support_is_metric_and_order_free(cands, mpp):
    """The count is geometry, not units or order: halving the m/px while doubling the tile and
    the px estimates, or doubling the metres with the m/px, leaves it unchanged, and so does
    reversing the candidates' order (each count moves with its candidate)."""
    c = np.array(cands, float)
    x, y, e, n, a = (c[None, :, i] for i in range(5))
    a = a.astype(bool)
    v = np.ones_like(a)
    base = quarter_support(x, y, e, n, a, v, 640.0, mpp)
    assert base.max() <= a.sum(), "a candidate can count only the others that are accepted"
    np.testing.assert_array_equal(quarter_support(2 * x, 2 * y, e, n, a, v, 1280.0, mpp / 2), base)
    np.testing.assert_array_equal(quarter_support(x, y, 2 * e, 2 * n, a, v, 640.0, 2 * mpp), base)
    r = slice(None, None, -1)
    np.testing.assert_array_equal(quarter_support(x[:, r], y[:, r], e[:, r], n[:, r], a[:, r], v, 640.0, mpp),
                                  base[:, r])


def _table(east, lg, ranks=None):
    lat, lon = local_to_latlon(np.asarray(east, float), np.zeros(len(east)), LAT0, LON0)
    return pd.DataFrame({"query_id": "q", "rank": ranks or list(range(1, len(east) + 1)), "lg_nfa": lg,
                         "n_inliers": 6, "x": 320.0, "y": 320.0, "lat": lat, "lon": lon})


def test_agreeing_accepted_estimates_chain_into_one_hypothesis_within_the_radius():
    """Estimates at 0, 4.9 and 9.8 m east, all accepted: with a 5-m radius each neighbour pair
    agrees, so single linkage makes one hypothesis of three (support 2 each); with 2.5 m none
    agree (three hypotheses, support 0). A rejected candidate 3 m east gets no hypothesis but
    counts the accepted estimates within the radius (5 m: those at 0 and 4.9 m; 2.5 m: the one
    at 4.9 m, 1.9 m away)."""
    df = _table([0.0, 4.9, 9.8, 3.0], [-3.0, -2.0, -1.0, 2.0])
    f = candidate_features(df, tile_size=640, n_slices=12, radius_m=5.0)
    assert f["hypothesis"].tolist() == [1, 1, 1, 0]
    assert f["support"].tolist() == [2, 2, 2, 2]
    np.testing.assert_allclose(f["east_m"], [0.0, 4.9, 9.8, 3.0], rtol=0, atol=1e-6)
    f = candidate_features(df, tile_size=640, n_slices=12, radius_m=2.5)
    assert f["hypothesis"].tolist() == [1, 2, 3, 0]
    assert f["support"].tolist() == [0, 0, 0, 1]


def test_hypotheses_are_numbered_by_their_best_rank_whatever_the_row_order():
    # rows out of rank order; ranks 3 and 1 agree (hypothesis 1), rank 2 stands alone (2)
    df = _table([0.0, 500.0, 1.0], [-1.0, -1.0, -1.0], ranks=[3, 2, 1])
    f = candidate_features(df, tile_size=640, n_slices=12)
    assert f["hypothesis"].tolist() == [1, 2, 1]
    assert f["support"].tolist() == [1, 0, 1]
    # local metres are around the rank-1 estimate (the third row)
    np.testing.assert_allclose(f["east_m"], [-1.0, 499.0, 0.0], rtol=0, atol=1e-6)


def test_padded_agreement_ignores_padding_slots():
    east = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    valid = np.array([[True, True, True], [True, False, False]])
    hyp, sup = agreement(east, np.zeros_like(east), np.ones_like(valid), valid, 5.0)
    assert hyp[1, 0] == 1 and sup[1, 0] == 0, "padding must not count as agreeing candidates"
    assert sup[0].tolist() == [2, 2, 2]


def test_model_features_are_clipped_and_scaled():
    df = _table([0.0, 1.0], [np.inf, -99.0]).assign(retrieval_score=[0.9, 0.7], n_inliers=[3, 12])
    f = candidate_features(df, tile_size=640, n_slices=12)
    assert f["lg_nfa"].tolist() == [5.0, -20.0]
    assert f["accepted"].tolist() == [0.0, 1.0]
    np.testing.assert_allclose(f["score_gap"], [0.0, 0.2], rtol=0, atol=1e-15)
    assert f["inlier_share"].tolist() == [0.25, 1.0]
    assert f["rank1"].tolist() == [1.0, 0.0]
    np.testing.assert_allclose(f["log_rank"], [0.0, np.log(2)], rtol=0, atol=0)
