"""OSA-CVL core (SPEC section 3): closed-form values, recovery, outliers, the null, invariance."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from _helpers import consistent_slices, unit
from slicecli import osa
from slicecli.nullmodel import BackgroundModel

NULL = BackgroundModel.default()
X1, Y1, X2, Y2 = 49.82, 5.48496e-3, 126.474, 3.59354e-4
K = (Y1 - Y2) / (X1 - X2)
B = Y1 - K * X1
X0 = -B / K
INT0 = X1 * Y1 + (X0 - X1) * Y1 / 2
BACKENDS = ["numpy", "numba"]


def q_hand(t):
    """SPEC 4's Q written out again, independently of the library."""
    if t < X1:
        return t * Y1 / INT0
    if t < X0:
        return (X1 * Y1 + (Y1 + K * t + B) * (t - X1) / 2) / INT0
    return 1.0


def lg(x):
    return math.log10(x)


# --- combinatorics -------------------------------------------------------------------------
def test_lg_comb_table_is_exact_up_to_64():
    t = osa.lg_comb_table(64)
    for n in range(65):
        for k in range(65):
            expected = math.log10(math.comb(n, k)) if 0 < k < n else 0.0
            assert t[n, k] == expected, (n, k)


# --- hand-built configurations ---------------------------------------------------------------
def test_zero_handling_by_hand():
    # n = 5, sorted errors [0, 0, 0, 0, 30]: the third smallest is 0, so index 2 -> 2e-4 and
    # index 3 -> 3e-4; index 4 (30 > 0) is untouched.
    curve = osa.lg_nfa_curve(np.array([0, 0, 0, 0, 30.0]), NULL)
    k3 = lg(3) + 1 * lg(q_hand(2e-4)) + lg(math.comb(5, 3)) + lg(math.comb(3, 2))
    k4 = lg(3) + 2 * lg(q_hand(3e-4)) + lg(math.comb(5, 4)) + lg(math.comb(4, 2))
    k5 = lg(3) + 3 * lg(q_hand(30.0)) + 0.0 + lg(math.comb(5, 2))
    np.testing.assert_allclose(curve, [k3, k4, k5], rtol=0, atol=1e-12)
    # no zero at index 2: nothing is bumped, the zeros of the pair stay
    curve = osa.lg_nfa_curve(np.array([0, 0, 5.0, 60.0, 140.0]), NULL)
    k3 = lg(3) + lg(q_hand(5.0)) + lg(10) + lg(3)
    k4 = lg(3) + 2 * lg(q_hand(60.0)) + lg(5) + lg(6)
    k5 = lg(3) + 3 * 0.0 + 0.0 + lg(10)  # 140 deg > x0: Q = 1
    np.testing.assert_allclose(curve, [k3, k4, k5], rtol=0, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_hand_built_n4(backend):
    # psi = 0: slices look N, E, S, W. The opposite pair (1, 3) gives the midpoint (105, 95);
    # there slice 0 is atan(5/45) and slice 2 atan(5/65) off its ray. Worked out by hand, the
    # other five candidates score -0.731 at best, this one -1.233 with all four slices.
    pts = np.array([[100, 50], [150, 100], [110, 160], [60, 90]], float)
    res = osa.estimate(pts, np.zeros(4), backend=backend)
    th0 = math.degrees(math.atan2(5, 45))
    th2 = math.degrees(math.atan2(5, 65))
    k3 = lg(2) + lg(q_hand(th2)) + lg(math.comb(4, 3)) + lg(math.comb(3, 2))
    k4 = lg(2) + 2 * lg(q_hand(th0)) + 0.0 + lg(math.comb(4, 2))
    assert k4 < k3
    assert res.lg_nfa == pytest.approx(k4, abs=1e-12)
    assert res.lg_nfa == pytest.approx(-1.23311, abs=1e-5)
    np.testing.assert_allclose(res.candidate, [105, 95], atol=1e-12)
    assert res.inliers.all() and res.accepted
    # L1 over the four lines x=100, x=110, y=100, y=90 is flat (20 px) on the square between
    # them; the start lies inside, so the refinement stays there
    np.testing.assert_allclose(res.xy, [105, 95], atol=1e-9)
    assert res.l1_final == pytest.approx(20.0, abs=1e-9)
    assert res.heading == 0.0
    np.testing.assert_allclose(res.theta, [th0, math.degrees(math.atan2(5, 45)), th2,
                                           math.degrees(math.atan2(5, 45))], atol=1e-9)
    # tau moves the decision, not the estimate
    strict = osa.estimate(pts, np.zeros(4), tau=-2.0, backend=backend)
    assert not strict.accepted and strict.lg_nfa == res.lg_nfa


@pytest.mark.parametrize("backend", BACKENDS)
def test_hand_enumeration_of_all_candidates(backend):
    # n = 4, psi = 10: every candidate and its score enumerated by hand (with acos, not the
    # library's atan2) and compared; no error is tiny, so rounding cannot flip the zero handling
    pts = np.array([[231, 127], [263, 204], [168, 293], [139, 197]], float)
    res = osa.estimate(pts, np.full(4, 10.0), backend=backend)
    u = unit([10, 100, 190, 280])
    best = math.inf
    for i in range(4):
        for j in range(i + 1, 4):
            pi, pj = pts[i], pts[j]
            if j - i == 2:
                r = pj - pi
                ang = math.degrees(math.acos(np.dot(-u[i], r) / np.linalg.norm(r)))
                if not ang < 45:
                    continue
                c = (pi + pj) / 2
            else:
                A = np.array([-u[i], u[j]]).T
                t, s = np.linalg.solve(A, pj - pi)
                if t < 0 or s < 0:
                    continue
                c = pi - t * u[i]
            th = []
            for k in range(4):
                v = pts[k] - c
                th.append(0.0 if k in (i, j) else
                          math.degrees(math.acos(np.clip(np.dot(u[k], v) / np.linalg.norm(v), -1, 1))))
            s_ = sorted(th)
            if s_[2] <= 0:
                s_ = [v + (ix * 1e-4 if (ix >= 2 and v <= 0) else 0) for ix, v in enumerate(s_)]
            for k in (3, 4):
                val = lg(2) + (k - 2) * lg(q_hand(s_[k - 1])) + (lg(math.comb(4, k)) if k < 4 else 0) \
                    + lg(math.comb(k, 2))
                best = min(best, val)
    assert res.lg_nfa == pytest.approx(best, abs=1e-9)
    assert np.isfinite(res.lg_nfa)


# --- recovery and outliers -------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n", [4, 6, 8, 12, 16])
def test_consistent_slices_recover_camera(n, backend, rng):
    for _ in range(20):
        cam = rng.uniform(100, 540, 2)
        psi = rng.uniform(0, 360)
        pts = consistent_slices(cam, psi, n, rng.uniform(20, 200, n))
        res = osa.estimate(pts, np.full(n, psi), backend=backend)
        assert np.abs(res.xy - cam).max() < 1e-6
        assert res.lg_nfa < 0 and res.accepted
        assert res.inliers.all()
        assert abs((res.heading - psi + 180) % 360 - 180) < 1e-9
        assert res.theta.max() < 1e-6


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n", [4, 6, 8, 12, 16])
def test_planted_outliers_are_exactly_rejected(n, backend, rng):
    for trial in range(20):
        cam = rng.uniform(150, 490, 2)
        psi = rng.uniform(0, 360)
        dist = rng.uniform(30, 200, n)
        pts = consistent_slices(cam, psi, n, dist)
        n_out = int(rng.integers(1, n // 3 + 1))
        bad = rng.choice(n, n_out, replace=False)
        # move each outlier 100-170 deg off its own ray, same distance. (More than 90: with n = 4
        # an outlier on the near side of an opposite pair's common line is consistent with a
        # second camera on that line, a genuinely ambiguous configuration, not a failure.)
        off = rng.uniform(100, 170, n_out) * rng.choice([-1, 1], n_out)
        az = psi + 360.0 * bad / n + off
        pts[bad] = cam + dist[bad, None] * unit(az)
        res = osa.estimate(pts, np.full(n, psi), backend=backend)
        assert sorted(np.flatnonzero(~res.inliers)) == sorted(bad), trial
        assert np.abs(res.xy - cam).max() < 1e-6
        assert res.accepted


# --- the null hypothesis -----------------------------------------------------------------------
def _null_sector(rng, Q, n):
    """Slice points uniform in each slice's search region (annular sector, +-90 deg around its
    ray: 90-deg HFoV plus a +-45-deg heading prior) around the true camera, headings within the
    prior: the paper's H0 (a query of white noise)."""
    cam = np.array([320.0, 320.0])
    psi = rng.uniform(0, 360, (Q, 1))
    az = psi + 360.0 * np.arange(n) / n + rng.uniform(-90, 90, (Q, n))
    rad = np.sqrt(rng.uniform(20 ** 2, 200 ** 2, (Q, n)))
    return cam + rad[..., None] * unit(az), psi + rng.uniform(-45, 45, (Q, n))


def _null_uniform(rng, Q, n):
    """Scene points uniform over a 640-px tile, headings uniform."""
    return rng.uniform(0, 640, (Q, n, 2)), rng.uniform(0, 360, (Q, n))


@pytest.mark.parametrize("make_null", [_null_sector, _null_uniform])
def test_null_hypothesis_false_alarms_are_rare(make_null):
    """Bound tested: P(lg NFA < tau | H0) <= 10**tau.

    Why: NFA = N_tests * P(event | H0) makes each test fire with probability <= eps / N_tests
    when thresholded at NFA < eps, so the expected number of eps-meaningful detections per
    query is <= eps (union bound), hence P(a null query is accepted) <= eps = 10**tau. At tau = 0
    (NFA < 1) this says "at most one false alarm per query on average", which bounds the share
    only trivially, so it is checked where it bites (tau = -1, -2), with a 3-sigma margin for
    4000 samples; at tau = 0 the measured share (0.7-6 %) is checked against 10 %.
    """
    rng = np.random.default_rng(7)
    Q, n = 4000, 12
    pts, hd = make_null(rng, Q, n)
    lgn = osa.estimate(pts, hd).lg_nfa
    for tau in (-1.0, -2.0):
        bound = 10 ** tau
        share = np.mean(lgn < tau)
        assert share <= bound + 3 * math.sqrt(bound * (1 - bound) / Q), (tau, share)
    assert np.mean(lgn < 0) < 0.10


# --- invariance --------------------------------------------------------------------------------
def _noisy_config(seed, n):
    rng = np.random.default_rng(seed)
    cam = rng.uniform(200, 440, 2)
    psi = rng.uniform(0, 360)
    pts = consistent_slices(cam, psi, n, rng.uniform(30, 180, n)) + rng.normal(0, 4, (n, 2))
    n_out = rng.integers(0, n // 3 + 1)
    pts[rng.choice(n, n_out, replace=False)] = rng.uniform(0, 640, (n_out, 2))
    return pts, psi + rng.normal(0, 3, n)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2 ** 31), n=st.sampled_from([4, 6, 8, 12, 16]),
       shift=st.tuples(st.floats(-5000, 5000), st.floats(-5000, 5000)),
       phi=st.floats(0, 360), backend=st.sampled_from(BACKENDS))
def test_translation_and_rotation_invariance(seed, n, shift, phi, backend):
    pts, hd = _noisy_config(seed, n)
    base = osa.estimate(pts, hd, backend=backend)
    moved = osa.estimate(pts + np.array(shift), hd, backend=backend)
    np.testing.assert_allclose(moved.xy, base.xy + np.array(shift), atol=1e-6)
    assert moved.lg_nfa == pytest.approx(base.lg_nfa, abs=1e-6)
    assert (moved.inliers == base.inliers).all()
    # rotate clockwise by phi about the tile centre; azimuths rotate by +phi
    c, s = math.cos(math.radians(phi)), math.sin(math.radians(phi))
    R = np.array([[c, -s], [s, c]])
    centre = np.array([320.0, 320.0])
    rot = osa.estimate((pts - centre) @ R.T + centre, hd + phi, backend=backend)
    np.testing.assert_allclose(rot.xy, (base.xy - centre) @ R.T + centre, atol=1e-6)
    assert rot.lg_nfa == pytest.approx(base.lg_nfa, abs=1e-6)
    assert (rot.inliers == base.inliers).all()
    assert abs((rot.heading - base.heading - phi + 180) % 360 - 180) < 1e-6


# --- heading mean --------------------------------------------------------------------------------
def test_mean_heading_unwraps_around_north():
    assert osa.mean_heading(np.array([350.0, 10.0, 0.0])) == pytest.approx(0.0, abs=1e-12)
    assert osa.mean_heading(np.array([358.0, 4.0])) == pytest.approx(1.0)
    assert osa.mean_heading(np.array([10.0, 20.0, 30.0])) == pytest.approx(20.0)
    # without wrap-around it is the plain arithmetic mean, not the circular one
    h = np.array([0.0, 0.0, 150.0])
    assert osa.mean_heading(h) == pytest.approx(50.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_heading_from_inliers_option(backend):
    pts = consistent_slices([300, 300], 30.0, 8, np.full(8, 100.0))
    pts[2] = [600, 10]
    hd = np.full(8, 30.0)
    hd[2] = 90.0
    allh = osa.estimate(pts, hd, backend=backend)
    inl = osa.estimate(pts, hd, heading_from="inliers", backend=backend)
    assert allh.heading == pytest.approx(30 + 60 / 8)
    assert not inl.inliers[2]
    assert inl.heading == pytest.approx(30.0)


# --- refinement ------------------------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_l1_refinement_never_increases_objective_and_is_optimal(backend, rng):
    n, Q = 12, 3000
    pts = rng.uniform(0, 640, (Q, n, 2))
    pts[: Q // 2] = np.stack([consistent_slices(rng.uniform(200, 440, 2), 0.0, n, rng.uniform(30, 180, n))
                              for _ in range(Q // 2)]) + rng.normal(0, 5, (Q // 2, n, 2))
    hd = np.zeros((Q, n))
    res = osa.estimate(pts, hd, backend=backend)
    ok = res.valid
    assert ok.sum() > Q // 2
    assert np.all(res.l1_final[ok] <= res.l1_start[ok] + 1e-9)
    # no point in a neighbourhood does better (the refinement finds the global minimum)
    d = -unit(360.0 * np.arange(n) / n)
    for q in np.flatnonzero(ok)[:200]:
        probe = res.xy[q] + rng.normal(0, 2.0, (64, 2))
        f = osa.l1_objective(probe, pts[q], d, res.inliers[q])
        assert f.min() >= res.l1_final[q] - 1e-9


def test_flat_l1_minimum_is_projected_not_rounded():
    # inliers {opposite pair, one more}: the sum of distances to the two parallel lines is
    # constant between them, so the minimum is a segment; the result is the point of that
    # segment nearest the start (the midpoint of the opposite pair), for both backends.
    pts = np.array([[75.98, 417.2], [0, 0], [0, 0], [85, 400], [0, 0], [0, 0],
                    [120, 460], [0, 0], [0, 0], [85, 500], [0, 0], [0, 0]], float)
    mask = np.zeros(12, bool)
    mask[[3, 6, 9]] = True
    u = unit(360.0 * np.arange(12) / 12)
    start = np.array([85.0, 450.0])
    n = 12
    I, J = np.triu_indices(n, 1)
    cand, valid, vertex, vok = osa.candidates(pts[None], u[None])
    xy, f0, f1 = osa._refine_l1(pts[None], u[None], vertex, vok, mask[None], start[None])
    f_all = osa.l1_objective(vertex[0][mask[I] & mask[J] & vok[0]], pts, -u, mask)
    assert f1[0] == pytest.approx(f_all.min(), abs=1e-9)
    # on line 6 (direction azimuth 180: vertical through x = 120)? line 6 passes p6 along +-y
    assert xy[0][0] == pytest.approx(120.0, abs=1e-9)
    assert xy[0][1] == pytest.approx(450.0, abs=1e-9)


# --- degenerate and bad input ---------------------------------------------------------------------
@pytest.mark.parametrize("backend", BACKENDS)
def test_all_points_equal_is_never_accepted(backend):
    res = osa.estimate(np.full((12, 2), 77.0), np.zeros(12), backend=backend)
    assert not res.accepted and res.lg_nfa > 0
    np.testing.assert_allclose(res.xy, [77, 77])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n", [3, 4])
def test_no_valid_candidate_parallel_or_backward_rays(n, backend):
    # every point lies behind the camera on its ray: no pair meets in front (t, s < 0) and the
    # opposite pairs (parallel rays, n = 4) fail the 45-degree rule
    cam = np.array([300.0, 200.0])
    pts = consistent_slices(cam, 10.0, n, np.full(n, -50.0))
    res = osa.estimate(pts, np.full(n, 10.0), backend=backend)
    assert res.lg_nfa == math.inf and not res.accepted and not res.valid
    assert not res.inliers.any()
    np.testing.assert_allclose(res.xy, pts.mean(axis=0))


def test_bad_input_raises_value_error():
    with pytest.raises(ValueError, match="at least 3 slices"):
        osa.estimate(np.zeros((2, 2)), np.zeros(2))
    with pytest.raises(ValueError, match="query 1: non-finite"):
        xy = np.ones((3, 5, 2))
        xy[1, 2, 0] = np.nan
        osa.estimate(xy, np.zeros((3, 5)))
    with pytest.raises(ValueError, match="non-finite"):
        osa.estimate(np.ones((5, 2)), np.array([0, 0, np.inf, 0, 0]))
    with pytest.raises(ValueError, match="shape"):
        osa.estimate(np.ones((5, 2)), np.zeros(4))
    with pytest.raises(ValueError, match="shape"):
        osa.estimate(np.ones((5, 3)), np.zeros(5))


def test_batch_equals_single_and_backends_agree(rng):
    n, Q = 12, 600
    pts = rng.uniform(0, 640, (Q, n, 2))
    good = rng.random(Q) < 0.6
    for q in np.flatnonzero(good):
        pts[q] = consistent_slices(rng.uniform(200, 440, 2), 33.0, n, rng.uniform(30, 180, n)) \
            + rng.normal(0, 3, (n, 2))
    hd = np.where(good[:, None], 33.0 + rng.normal(0, 2, (Q, n)), rng.uniform(0, 360, (Q, n)))
    a = osa.estimate(pts, hd, backend="numpy")
    b = osa.estimate(pts, hd, backend="numba")
    fin = np.isfinite(a.lg_nfa)
    assert (fin == np.isfinite(b.lg_nfa)).all()
    np.testing.assert_allclose(a.lg_nfa[fin], b.lg_nfa[fin], atol=1e-9)
    assert (a.inliers == b.inliers).all()
    np.testing.assert_allclose(a.xy, b.xy, atol=1e-6)
    np.testing.assert_allclose(a.theta, b.theta, atol=1e-6)
    for q in range(0, Q, 37):
        one = osa.estimate(pts[q], hd[q], backend="numpy")
        assert one.lg_nfa == a.lg_nfa[q] or (np.isinf(one.lg_nfa) and np.isinf(a.lg_nfa[q]))
        np.testing.assert_allclose(one.xy, a.xy[q], atol=1e-9)
    # chunking does not change the result
    c = osa.estimate(pts, hd, backend="numpy", chunk=7)
    np.testing.assert_array_equal(c.lg_nfa, a.lg_nfa)


def test_l1_camera_uses_every_slice(rng):
    cam = np.array([300.0, 250.0])
    pts = consistent_slices(cam, 15.0, 12, rng.uniform(40, 150, 12))
    np.testing.assert_allclose(osa.l1_camera(pts[None], np.full((1, 12), 15.0))[0], cam, atol=1e-9)
    # one outlier pulls the unrobust fit (the robust estimate ignores it)
    pts[4] += [0, 120]
    step1 = osa.l1_camera(pts[None], np.full((1, 12), 15.0))[0]
    robust = osa.estimate(pts, np.full(12, 15.0))
    assert np.abs(robust.xy - cam).max() < 1e-6
    d = -unit(15.0 + 30.0 * np.arange(12))
    f = lambda c: osa.l1_objective(c[None], pts, d, np.ones(12, bool))[0]  # noqa: E731
    assert f(step1) <= f(cam) + 1e-9  # it is the L1 optimum over all slices


def test_pruned_kernel_agrees_with_numpy_across_noise_levels():
    # the compiled kernel skips work that cannot beat the best candidate so far; check that it
    # never changes a result, from nearly exact data to heavy noise. (On exactly consistent
    # points the errors are rounding noise, ~1e-14 deg, whose log differs between any two
    # implementations; test_consistent_slices_recover_camera covers that case.)
    rng = np.random.default_rng(99)
    n, per = 12, 250
    xs, hs = [], []
    for sigma in (1e-3, 0.05, 0.5, 3.0, 10.0, 40.0):
        for _ in range(per):
            cam = rng.uniform(150, 490, 2)
            psi = rng.uniform(0, 360)
            p = consistent_slices(cam, psi, n, rng.uniform(20, 200, n)) + rng.normal(0, sigma, (n, 2))
            k = rng.integers(0, 4)
            p[rng.choice(n, k, replace=False)] = rng.uniform(0, 640, (k, 2))
            xs.append(p)
            hs.append(psi + rng.normal(0, min(sigma, 5.0), n))
    xy, hd = np.stack(xs), np.stack(hs)
    a = osa.estimate(xy, hd, backend="numpy")
    b = osa.estimate(xy, hd, backend="numba")
    fin = np.isfinite(a.lg_nfa)
    assert (fin == np.isfinite(b.lg_nfa)).all()
    np.testing.assert_allclose(b.lg_nfa[fin], a.lg_nfa[fin], rtol=1e-10, atol=1e-8)
    assert (a.inliers == b.inliers).all()
    np.testing.assert_allclose(b.xy, a.xy, atol=1e-6)


def test_numba_threads_change_no_bit():
    """Big batches run the compiled kernel on several threads; each query is computed alone, so
    the result equals the one-thread run exactly."""
    pytest.importorskip("numba")
    from slicecli import _osa_numba
    from slicecli.nullmodel import BackgroundModel

    rng = np.random.default_rng(3)
    Q, n = 9000, 12
    xy = rng.uniform(0, 640, (Q, n, 2))
    hd = rng.uniform(0, 360, (Q, n))
    a = osa.estimate(xy, hd, backend="numba")
    import slicecli.osa as O

    one = _osa_numba.run(xy, hd, BackgroundModel.default(), 0.0, "all", True, O.lg_comb_table(n), O.ZERO_STEP,
                         O.OPPOSITE_MAX_DEG, O.L1_TIE, threads=1)
    np.testing.assert_array_equal(one["xy"], a.xy)
    np.testing.assert_array_equal(one["lg_nfa"], a.lg_nfa)
    np.testing.assert_array_equal(one["theta"], a.theta)
