"""The calibrated slice decision (slicecli.estimators.match) in closed form: the replacement rule,
the Platt fit, the labels, the shares and the threshold rule."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from slicecli.errors import SlicecliError
from slicecli.estimators.match import (IDENTITY, MAX_WRONG, MIN_ROTN, MatchCalibration, candidate_shares,
                                       choose_threshold, fit_platt, redecide, right_slices)


def test_identity_replaces_exactly_the_slices_the_network_calls_no_match():
    """Uncalibrated: p(no match) = sigmoid(-z) >= 0.5 iff z <= 0; anything else changes what
    bev-net has always done without a calibration."""
    z = np.array([-3.0, -1e-12, 0.0, 1e-12, 2.0])
    assert IDENTITY.replaced(z).tolist() == [True, True, True, False, False]
    assert np.allclose(IDENTITY.p_match(z), 1 / (1 + np.exp(-z)), rtol=0, atol=1e-15)


def test_calibrated_rule_is_the_closed_form_threshold_on_the_logit():
    """a = 2, c = -1, t = 0.3: replace iff 1 - sigmoid(2 z - 1) >= 0.3 iff z <= (1 + ln(7/3)) / 2."""
    cal = MatchCalibration(a=2.0, c=-1.0, match_threshold=0.3)
    z0 = (1.0 + math.log(7.0 / 3.0)) / 2.0
    eps = 1e-9  # far above the float rounding of 2 z - 1 (~1e-16 relative)
    assert cal.replaced(np.array([z0 - eps, z0 + eps])).tolist() == [True, False]
    assert cal.p_match(z0) == pytest.approx(0.7, abs=1e-12)
    assert not MatchCalibration(match_threshold=1.0).replaced(np.array([-1e300, 0.0])).any(), \
        "t = 1: 1 - p(match) >= 1 never holds for a finite logit"


@settings(max_examples=60, deadline=None)
@given(a=st.floats(0.05, 20), c=st.floats(-20, 20), t=st.floats(0.01, 0.99), z=st.floats(-50, 50))
def test_replaced_agrees_with_the_probability_away_from_the_boundary(a, c, t, z):
    cal = MatchCalibration(a=a, c=c, match_threshold=t)
    p_nm = 1.0 - float(cal.p_match(z))
    if abs(p_nm - t) > 1e-9:  # the two forms round differently only at the boundary
        assert bool(cal.replaced(np.array([z]))[0]) == (p_nm >= t)


def test_platt_on_two_logit_values_is_the_closed_form_interpolation():
    """With z in {0, 1} the logistic MLE fits each group's rate exactly: c = logit(p0),
    a = logit(p1) - logit(p0) (p0 = 1/4 at z = 0, p1 = 4/5 at z = 1)."""
    z = np.array([0.0] * 4 + [1.0] * 5)
    y = np.array([1, 0, 0, 0] + [1, 1, 1, 1, 0], dtype=bool)
    a, c, a_peak = fit_platt(z, y)
    assert a_peak == 0.0
    lg = lambda p: math.log(p / (1 - p))  # noqa: E731
    # the ridge 1e-6 moves the optimum by ~1e-6 / curvature (~1): 1e-5 is ten times that
    assert c == pytest.approx(lg(0.25), abs=1e-5) and a == pytest.approx(lg(0.8) - lg(0.25), abs=1e-5)


def test_platt_converges_on_logits_far_from_zero():
    """Logits bunched far from 0 (bev-net searched at 35 m: z ~ -5 +- 0.3) are still the
    closed-form two-group fit. A full Newton step from the identity (a = 1, c = 0: p(1 - p) ~ 0.007)
    overshot there, and the fit came out with a slope of ~1e11 that replaced every slice."""
    z = np.array([-5.0] * 1000 + [-4.7] * 1000)
    y = np.array(([1] * 100 + [0] * 900) + ([1] * 600 + [0] * 400), dtype=bool)
    a, c, _ = fit_platt(z, y)
    lg = lambda p: math.log(p / (1 - p))  # noqa: E731
    a_ref = (lg(0.6) - lg(0.1)) / 0.3
    c_ref = lg(0.1) + 5.0 * a_ref
    # the ridge 1e-6 |w|^2 moves the optimum by <= 1e-6 |w| / (the Hessian's smallest eigenvalue,
    # ~0.3 here) ~ 1.5e-4: 1e-3 is several times that
    assert a == pytest.approx(a_ref, abs=1e-3) and c == pytest.approx(c_ref, abs=1e-3)


def test_platt_refuses_what_it_cannot_fit():
    with pytest.raises(SlicecliError, match="nothing to fit"):
        fit_platt(np.array([0.0, 1.0]), np.array([True, True]))
    with pytest.raises(SlicecliError, match="slope"):  # right at 2/3 of z = 0, 1/3 of z = 1: a = -ln 4 < 0
        fit_platt(np.array([0.0, 0.0, 0.0, 1.0, 1.0, 1.0]), np.array([1, 1, 0, 0, 0, 1], bool))


def test_redecide_takes_the_null_points_of_the_replaced_slices_only():
    raw = np.array([[[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]])
    null = np.full((1, 3, 2), -7.0)
    out = redecide(raw, np.array([[-1.0, 1.0, 0.0]]), null, IDENTITY)
    assert out.tolist() == [[[-7.0, -7.0], [3.0, 4.0], [-7.0, -7.0]]]


def test_right_slices_measure_the_angle_at_the_true_camera():
    """Camera (100, 100), heading 0 (north, image -y), 12 slices 30 deg apart: slice 0 looks north,
    slice 3 east. A point due north is right for slice 0 and 90 deg off for slice 3."""
    raw = np.zeros((2, 12, 2))
    raw[:, :] = [100.0, 100.0]  # at the camera: no direction, 180 deg
    raw[:, 0] = [100.0, 50.0]   # north of the camera
    raw[:, 3] = [150.0, 100.0]  # east
    raw[:, 6] = [103.0, 150.0]  # south, 3.4 deg off (atan(3/50))
    cam = np.array([[100.0, 100.0]] * 2)
    r = right_slices(raw, cam, np.zeros(2), np.array([True, False]), 5.0)
    assert np.flatnonzero(r[0]).tolist() == [0, 3, 6]
    assert not r[1].any(), "a tile that misses the camera has no right slice"
    assert np.flatnonzero(right_slices(raw, cam, np.zeros(2), np.array([True, True]), 3.0)[0]).tolist() == [0, 3]
    turned = right_slices(raw, cam, np.full(2, 90.0), np.array([True, True]), 5.0)[0]
    assert not turned[0] and not turned[3], "heading 90: slice 0 looks east, slice 3 south"


def test_candidate_shares_closed_form():
    acc = np.array([1, 0, 1, 1, 0, 0], bool)
    pos = np.array([1, 1, 0, 0, 0, 1], bool)
    inside = np.array([1, 1, 1, 0, 0, 1], bool)
    rank = np.array([1, 2, 1, 2, 1, 1])
    s = candidate_shares(acc, pos, inside, rank)
    assert s["positives"] == pytest.approx(100 / 3) and s["wrong"] == pytest.approx(50.0)
    # rank 1: (pos, acc) = (1,1) TP, (0,1) FP, (0,0) TN, (1,0) FN
    assert (s["tp"], s["fp"], s["tn"], s["fn"]) == (1, 1, 1, 1) and s["tpr"] == 50.0 and s["rotn"] == 50.0


def test_threshold_rule_most_positives_among_the_feasible_else_fewest_wrong():
    row = lambda t, p, w, r: {"match_threshold": t, "positives": p, "wrong": w, "rotn": r}  # noqa: E731
    table = [row(0.3, 70, 2.0, 95), row(0.5, 80, MAX_WRONG, MIN_ROTN), row(0.7, 90, 6.0, 95), row(0.8, 80, 1, 99)]
    assert choose_threshold(table)["match_threshold"] == 0.8, "ties on positives -> the larger threshold"
    assert choose_threshold([row(0.5, 80, 9, 95), row(0.6, 70, 5, 80)])["match_threshold"] == 0.6


def test_calibration_json_round_trips_bit_identically(tmp_path):
    cal = MatchCalibration(a=1 / 3, c=-math.pi, match_threshold=0.35, fitted_on=["x"], summary={"n": 1})
    back = MatchCalibration.read(cal.write(tmp_path / "c.json"))
    assert back == cal and back.a.hex() == (1 / 3).hex()


@pytest.mark.parametrize("body, msg", [("[]", "JSON object"), ('{"a": -1}', "a must be positive"),
                                       ('{"match_threshold": 0}', r"\(0, 1\]"), ('{"b": 1}', "unknown"),
                                       ("{", "not readable JSON")])
def test_bad_calibration_file_is_one_line_naming_it(tmp_path, body, msg):
    p = tmp_path / "bad.json"
    p.write_text(body)
    with pytest.raises(SlicecliError, match=msg) as e:
        MatchCalibration.read(p)
    assert "bad.json" in str(e.value) and "\n" not in str(e.value)


def test_platt_with_the_peak_interpolates_three_points_exactly():
    """Three (z, peak) points not on a line: the 3-parameter MLE fits each point's rate, i.e.
    logit(rate_i) = a z_i + a_peak peak_i + c, a 3 x 3 linear system."""
    pts = [(0.0, 0.0, 1, 4), (1.0, 0.0, 4, 5), (0.0, -1.0, 1, 5)]  # (z, peak, right, of)
    z = np.concatenate([[p[0]] * p[3] for p in pts])
    pk = np.concatenate([[p[1]] * p[3] for p in pts])
    y = np.concatenate([[True] * p[2] + [False] * (p[3] - p[2]) for p in pts])
    a, c, a_peak = fit_platt(z, y, pk)
    lg = lambda p: math.log(p / (1 - p))  # noqa: E731
    want = np.linalg.solve(np.array([[0, 0, 1], [1, 0, 1], [0, -1, 1.0]]), [lg(1 / 4), lg(4 / 5), lg(1 / 5)])
    assert np.allclose([a, a_peak, c], want, atol=1e-5)
    cal = MatchCalibration(a=a, c=c, a_peak=a_peak)
    assert cal.p_match(1.0, 0.0) == pytest.approx(0.8, abs=1e-5)
    with pytest.raises(SlicecliError, match="match_peak"):
        cal.replaced(np.zeros(2))
