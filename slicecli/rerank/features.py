"""World-coordinate evidence of the candidates of each query (issue 21): where each candidate
puts the camera, which candidates agree, and how far from its tile's centre it puts it.

Input: a localization table (LOC.csv's columns) with several references per query --
``query_id``, ``rank`` (1 = best retrieval score), ``lg_nfa``, ``n_inliers``, ``x``, ``y`` (px in
the pair's tile frame), ``lat``, ``lon`` (deg, the estimate) and, where known,
``retrieval_score`` and ``gps_dist_m`` (m, the tile's distance from the query's rough GPS fix,
RET.csv's column). Output: one row per candidate, in the input's order:

    east_m, north_m  the estimate in local metres around the query's rank-1 estimate
    hypothesis       1, 2, ... : the accepted candidates (lg NFA < tau) whose estimates agree
                     within ``radius_m`` (single linkage: a chain of agreeing estimates is one
                     hypothesis), numbered by their best retrieval rank; 0 for a rejected one
    support          accepted candidates other than this one in its hypothesis; for a rejected
                     candidate, the accepted ones within ``radius_m`` of its estimate
    centrality       distance of the estimate from the tile-frame centre, in tile units
                     (hypot(x - S/2, y - S/2) / S for an S-px tile: 0 at the centre, 0.5 at an
                     edge's midpoint). Tiles overlap (VIGOR: stride S/2), so the camera lies in up
                     to four tiles; the positive is the one whose centre is nearest, so among
                     candidates that agree the most central one is the positive.
    off_centre       1 where the estimate lies outside its tile's central quarter (L-infinity
                     distance from the centre > S/4), else 0. The positive is the tile whose
                     central quarter holds the camera (SPEC 2), a square, which the round
                     ``centrality`` only approximates: a right estimate off the central quarter
                     marks a semi-positive, however near the centre it is in ``centrality``.
    quarter_support  the other accepted candidates of the list whose estimates lie in this
                     candidate's central quarter (each estimate carried into this tile's pixel
                     frame through the run's m/px). When the positive and its semi-positive
                     neighbours all localize the camera, every estimate lies in the positive's
                     quarter and in none of theirs, so the neighbours' evidence counts for the
                     positive even where its own is the weaker. NaN without the m/px.

The estimator's own evidence, where the run has it (issue 31; NaN otherwise, and a model is
then fitted without it):

    single_log_dist  ln(1 + d / 1 m), d = distance (m, capped at SINGLE_DIST_CAP_M) between the
                     single-shot pose (LOC.single.csv: the same matcher on the whole panorama)
                     and the fused slice pose: two independent looks agreeing on a right tile
    single_score     the single-shot score; single_score_gap: the query's best single-shot
                     score minus this candidate's
    slice_score_mean the mean per-slice score (LOC.poses.csv; bev-net: 1 - p(no match), bev: the
                     NCC); slice_score_gap: the query's best mean minus this candidate's
    raw_lg_nfa       lg NFA of the slices' own points with the estimator's no-match
                     replacement undone (LOC.poses.csv raw_x, raw_y; bev-net), clipped

Overlapping tiles that contain the camera localize it at the same place; wrong tiles scatter:
the agreement of independent estimates is the evidence a single NFA cannot give. Pure numpy
over padded (queries x candidates) arrays; no I/O.
"""

from __future__ import annotations

import numpy as np

from slicecli.datasets import CENTRAL_QUARTER_HALF, square_distance

#: The default agreement radius (m): a few times bev's median error on semi-positives (0.5 m).
RADIUS_M = 5.0

#: lg NFA is clipped to this range in the model's inputs (an unmeaningful candidate's lg NFA can
#: be +inf; the strongest ones reach -40 and would dominate a linear model).
LG_NFA_RANGE = (-20.0, 5.0)

#: The model's inputs, in order, with what each means (docs/rerank.md repeats this table).
MODEL_FEATURES = {
    "lg_nfa": "lg NFA of the candidate, clipped to LG_NFA_RANGE",
    "accepted": "1 if lg NFA < tau",
    "rank1": "1 for the retrieval's rank-1 candidate",
    "log_rank": "ln(retrieval rank)",
    "score_gap": "rank-1 retrieval score minus this candidate's (0 where scores are unknown)",
    "inlier_share": "OSA-CVL inliers / slices",
    "support": "accepted candidates agreeing with this one (see module docstring)",
    "centrality": "distance of the estimate from the tile centre, tile units",
    "off_centre": "1 if the estimate lies outside the tile's central quarter (L-inf distance from the centre > 1/4 tile)",
    "quarter_support": "other accepted candidates whose estimates lie in this tile's central quarter",
    "gps_km": "distance of the candidate tile from the query's GPS fix, km (RET.csv gps_dist_m)",
    "single_log_dist": "ln(1 + metres between the single-shot pose and the fused pose, capped at 200 m)",
    "single_score": "the single-shot pose's score (LOC.single.csv)",
    "single_score_gap": "the query's best single-shot score minus this candidate's",
    "slice_score_mean": "mean per-slice score (LOC.poses.csv)",
    "slice_score_gap": "the query's best mean per-slice score minus this candidate's",
    "raw_lg_nfa": "lg NFA of the slices' own points, the no-match replacement undone (LOC.poses.csv raw_x, raw_y), "
                  "clipped to LG_NFA_RANGE",
}

#: Features a run may lack (no GPS fix, no single shot, no per-slice scores): a model is fitted
#: without them where the calibration run has none, and a model that uses one refuses a run
#: without it.
OPTIONAL_FEATURES = ("quarter_support", "gps_km", "single_log_dist", "single_score", "single_score_gap", "slice_score_mean",
                     "slice_score_gap", "raw_lg_nfa")

#: The candidate-table columns the estimator's evidence comes from (NaN where a pair has none):
#: the single-shot pose's lat/lon (deg) and score, and the pair's mean per-slice score.
EVIDENCE_COLUMNS = ("single_lat", "single_lon", "single_score", "slice_score_mean", "raw_lg_nfa")

#: Beyond this distance (m) single shot and slices simply disagree: a wrong tile's two looks land
#: anywhere, and a linear model must not be driven by how far apart.
SINGLE_DIST_CAP_M = 200.0

#: Bumped whenever a feature's definition changes: a model fitted on other definitions is refused.
#: 2: the single-shot and per-slice score features (issue 31); 3: raw_lg_nfa (issue 30's evidence);
#: 4: off_centre (issue 31: semi-positives kept at rank 1); 5: quarter_support (issue 31).
FEATURES_VERSION = 5


def padded(query_id, rank):
    """Group rows by query: ``(q, pos, order)`` with ``q`` the query index of each row (order of
    first appearance), ``pos`` its column in the padded (Q, K) arrays (candidates sorted by rank,
    then row order) and ``K`` = the most candidates of one query."""
    import pandas as pd

    q, _ = pd.factorize(np.asarray(query_id), sort=False)
    order = np.lexsort((np.arange(len(q)), np.asarray(rank, float), q))
    pos = np.empty(len(q), np.int64)
    qs = q[order]
    starts = np.r_[0, np.flatnonzero(np.diff(qs)) + 1]
    counts = np.diff(np.r_[starts, len(qs)])
    pos[order] = np.arange(len(qs)) - np.repeat(starts, counts)
    return q, pos, int(counts.max()) if len(counts) else 0


def agreement(east, north, accepted, valid, radius_m: float):
    """Hypotheses and support of padded candidates (arrays (Q, K): metres, bools; ``valid``
    marks real candidates). Returns ``(hypothesis, support)`` (Q, K) int arrays as the module
    docstring defines them; candidate columns are in rank order, so hypotheses are numbered by
    their best rank."""
    Q, K = east.shape
    d = np.hypot(east[:, :, None] - east[:, None, :], north[:, :, None] - north[:, None, :])
    close = (d <= radius_m) & valid[:, :, None] & valid[:, None, :]
    acc = accepted & valid
    link = close & acc[:, :, None] & acc[:, None, :]
    reach = link | (np.eye(K, dtype=bool)[None] & acc[:, :, None])
    for _ in range(max(1, int(np.ceil(np.log2(max(K, 2)))))):  # squaring: paths of length 2^i
        reach = np.matmul(reach.astype(np.float32), reach.astype(np.float32)) > 0
    size = reach.sum(axis=2)
    support = np.where(acc, size - 1, (close & acc[:, None, :] & ~np.eye(K, dtype=bool)[None]).sum(axis=2))
    root = np.where(acc, np.argmax(reach, axis=2), -1)  # the best-ranked member names the hypothesis
    is_root = acc & (root == np.arange(K)[None, :])
    number = np.cumsum(is_root, axis=1)
    hyp = np.where(acc, np.take_along_axis(number, np.maximum(root, 0), axis=1), 0)
    return hyp.astype(np.int64), support.astype(np.int64)


def centrality(x, y, tile_size):
    """Distance of the estimate ``(x, y)`` (px) from the centre of an ``tile_size``-px tile frame,
    in tile units."""
    s = np.asarray(tile_size, float)
    return np.hypot(np.asarray(x, float) - s / 2.0, np.asarray(y, float) - s / 2.0) / s


def off_centre(x, y, tile_size):
    """1.0 where the estimate ``(x, y)`` (px) lies outside the central quarter of its
    ``tile_size``-px tile (``max(|x - S/2|, |y - S/2|) > S/4``), else 0.0; NaN stays NaN."""
    d = square_distance(x, y, tile_size)
    return np.where(np.isnan(d), np.nan, (d > CENTRAL_QUARTER_HALF * np.asarray(tile_size, float)).astype(float))


def quarter_support(x, y, east, north, accepted, valid, tile_size, mpp):
    """Padded candidates (arrays (Q, K)): ``x``, ``y`` each estimate in its own tile frame (px),
    ``east``, ``north`` the same estimates in one local metric frame per query (m), ``accepted``,
    ``valid`` bools, ``tile_size`` (px) and ``mpp`` (m/px) numbers or (Q, K). Returns (Q, K)
    float: for each candidate i, the other valid accepted candidates j whose estimate, carried
    into i's frame (``x_i + (e_j - e_i) / mpp``, ``y_i - (n_j - n_i) / mpp``: rows run south),
    lies in i's central quarter (L-inf distance from the centre <= S/4, :func:`off_centre`'s
    complement); NaN where ``mpp`` is NaN."""
    Q, K = np.shape(x)
    S = np.broadcast_to(np.asarray(tile_size, float), (Q, K))[:, :, None]
    m = np.broadcast_to(np.asarray(mpp, float), (Q, K))[:, :, None]
    with np.errstate(invalid="ignore"):
        xi = np.asarray(x, float)[:, :, None] + (east[:, None, :] - east[:, :, None]) / m
        yi = np.asarray(y, float)[:, :, None] - (north[:, None, :] - north[:, :, None]) / m
        inside = square_distance(xi, yi, S) <= CENTRAL_QUARTER_HALF * S
    other = (valid & accepted)[:, None, :] & ~np.eye(K, dtype=bool)[None]
    count = (inside & other).sum(axis=2).astype(float)
    return np.where(np.isnan(m[:, :, 0]), np.nan, count)


def candidate_features(df, *, tile_size, n_slices: int, tau: float = 0.0, radius_m: float = RADIUS_M, mpp=None):
    """Evidence of every candidate of ``df`` (a localization table, see the module docstring):
    a DataFrame in ``df``'s row order with ``east_m``, ``north_m``, ``hypothesis``, ``support``,
    ``centrality`` and the :data:`MODEL_FEATURES` columns. ``tile_size``: px (one number or one
    per row); ``n_slices``: slices per panorama (for the inlier share); ``mpp``: the tiles' m/px
    (one number or one per row; None: ``quarter_support`` is NaN)."""
    import pandas as pd

    from slicecli.geo import latlon_to_local

    n = len(df)
    q, pos, K = padded(df["query_id"].to_numpy(), df["rank"].to_numpy(float))
    Q = int(q.max()) + 1 if n else 0
    rank = df["rank"].to_numpy(float)
    lg = df["lg_nfa"].to_numpy(float)
    lat, lon = df["lat"].to_numpy(float), df["lon"].to_numpy(float)
    first = pos == 0  # each query's best-ranked candidate
    lat0 = np.full(Q, np.nan)
    lon0 = np.full(Q, np.nan)
    lat0[q[first]], lon0[q[first]] = lat[first], lon[first]
    east, north = latlon_to_local(lat, lon, lat0[q], lon0[q])
    accepted = lg < tau
    valid = np.zeros((Q, K), bool)
    valid[q, pos] = True
    pe, pn = np.zeros((Q, K)), np.zeros((Q, K))
    pe[q, pos], pn[q, pos] = east, north
    pa = np.zeros((Q, K), bool)
    pa[q, pos] = accepted
    hyp, sup = agreement(pe, pn, pa, valid, radius_m)
    ex, ey = df["x"].to_numpy(float), df["y"].to_numpy(float)  # the estimates in the tile frame, px
    px, py, ps, pm = np.zeros((Q, K)), np.zeros((Q, K)), np.ones((Q, K)), np.ones((Q, K))
    px[q, pos], py[q, pos] = ex, ey
    ps[q, pos] = np.broadcast_to(np.asarray(tile_size, float), (n,))
    pm[q, pos] = np.broadcast_to(np.asarray(np.nan if mpp is None else mpp, float), (n,))
    qsup = quarter_support(px, py, pe, pn, pa, valid, ps, pm)
    if "retrieval_score" in df.columns:
        score = pd.to_numeric(df["retrieval_score"], errors="coerce").to_numpy(float)
    else:
        score = np.full(n, np.nan)
    top = np.full(Q, np.nan)
    top[q[first]] = score[first]
    gap = top[q] - score
    gap = np.where(np.isfinite(gap), gap, 0.0)
    cen = centrality(ex, ey, tile_size)
    gps = (pd.to_numeric(df["gps_dist_m"], errors="coerce").to_numpy(float) / 1000.0 if "gps_dist_m" in df.columns
           else np.full(n, np.nan))

    def column(name):
        return (pd.to_numeric(df[name], errors="coerce").to_numpy(float) if name in df.columns
                else np.full(n, np.nan))

    def gap_to_best(v):
        """The query's best (largest) finite value minus each candidate's (NaN where none)."""
        best = np.full(Q, -np.inf)
        np.maximum.at(best, q, np.where(np.isfinite(v), v, -np.inf))
        return np.where(np.isfinite(v) & np.isfinite(best[q]), best[q] - v, np.nan)

    se, sn = latlon_to_local(column("single_lat"), column("single_lon"), lat, lon)
    single_d = np.minimum(np.hypot(se, sn), SINGLE_DIST_CAP_M)
    single_score, slice_mean = column("single_score"), column("slice_score_mean")
    raw = column("raw_lg_nfa")  # NaN stays NaN (no raw points); +inf (no meaningful candidate) is clipped
    raw = np.where(np.isnan(raw), np.nan, np.clip(raw, *LG_NFA_RANGE))
    return pd.DataFrame({
        "east_m": east, "north_m": north, "hypothesis": hyp[q, pos], "support": sup[q, pos], "centrality": cen,
        "off_centre": off_centre(ex, ey, tile_size), "quarter_support": qsup[q, pos],
        "lg_nfa": np.clip(np.nan_to_num(lg, nan=LG_NFA_RANGE[1]), *LG_NFA_RANGE), "accepted": accepted.astype(float),
        "rank1": (rank == 1).astype(float), "log_rank": np.log(np.maximum(rank, 1.0)), "score_gap": gap,
        "inlier_share": df["n_inliers"].to_numpy(float) / float(n_slices), "gps_km": gps,
        "single_log_dist": np.log1p(single_d), "single_score": single_score,
        "single_score_gap": gap_to_best(single_score), "slice_score_mean": slice_mean,
        "slice_score_gap": gap_to_best(slice_mean), "raw_lg_nfa": raw,
    }, index=df.index)


def slice_score_mean(scores) -> np.ndarray:
    """Mean per-slice score of each pair: ``scores`` (N, n) (NaN: a slice without one); NaN for
    a pair with none (an estimator without scores)."""
    s = np.asarray(scores, float)
    if s.ndim != 2 or not s.size:
        return np.full(len(s), np.nan)
    ok = np.isfinite(s)
    with np.errstate(invalid="ignore"):
        return np.where(ok.any(axis=1), np.where(ok, s, 0.0).sum(axis=1) / np.maximum(ok.sum(axis=1), 1), np.nan)


def raw_lg_nfa(raw_xy, heading) -> np.ndarray:
    """lg NFA (SPEC 4's background model) of each pair's slices at their own points, the
    estimator's no-match replacement undone: ``raw_xy (P, n, 2)`` px, ``heading (P, n)`` deg; NaN
    for a pair with a missing value (an estimator without raw points)."""
    from slicecli import osa

    raw_xy, heading = np.asarray(raw_xy, float), np.asarray(heading, float)
    out = np.full(len(raw_xy), np.nan)
    ok = np.isfinite(raw_xy).all(axis=(1, 2)) & np.isfinite(heading).all(axis=1) if raw_xy.size else np.zeros(0, bool)
    if ok.any() and raw_xy.shape[1] >= 3:
        # one backend for every batch size: the stage (chunk by chunk) and the report (a whole
        # run) must give bit-identical features, and numba's kernel differs from numpy's by ~1e-12
        out[ok] = osa.estimate(raw_xy[ok], heading[ok], backend="numpy").lg_nfa
    return out
