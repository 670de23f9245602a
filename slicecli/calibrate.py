"""Stage: calibrate -- re-fit the background model Q(theta) from runs under the null hypothesis.

Input: a localization run whose references are wrong for (part of) the queries, e.g.
``make-pairs --mode random`` -> ``localize --pairs``. The slice errors ``theta`` (deg) come from
the sidecar ``LOC.slices.csv``; by default only those of the pairs whose reference is wrong
(``positive`` false in ``LOC.csv``), with ``use_all`` every pair's. In every pair the two
smallest errors are dropped: the final camera lies on the lines of (at least) two slices -- the
pair that made the winning candidate, or the two lines of the L1 vertex -- so their errors are 0
by construction (SPEC 3 step 5 sets them to 0 for the same reason), not draws from the null; the
other ``n - 2`` are the null sample. Keeping them would put a spike of 2/n of the mass at 0.

Fit (documented choice): **least squares on the histogram density**. The thetas are binned in
[0, 180] deg (``bin_deg`` wide, density normalised so the histogram integrates to 1); the model

    m(t) = h                          0 <= t < x1
    m(t) = h (x0 - t) / (x0 - x1)     x1 <= t < x0
    m(t) = 0                          t >= x0

is fitted over ``(x1, x0, h)`` with ``0 < x1 < x0 <= 180`` (theta never exceeds 180): for each ``(x1, x0)`` on a 0.5-deg grid the best ``h`` is the
closed-form linear least-squares value; the best grid point is then polished with Nelder-Mead.
Least squares rather than maximum likelihood because a likelihood with a hard zero at ``x0`` is
dominated by the few largest errors (any theta beyond ``x0`` has zero likelihood), while the
histogram fit treats a thin tail as the small residual it is. The model is saved in the
:class:`~slicecli.nullmodel.BackgroundModel` format: ``x1``, ``y1 = h`` and a second point on the
line at ``x2 = x1 + 0.9 (x0 - x1)`` (``y2 = 0.1 h``). Only the shape matters: Q divides by
``int0``. The goodness of fit is the Kolmogorov-Smirnov distance between the thetas' empirical
CDF and the model's Q (reported for the fit and for SPEC section 4's constants).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError, first_line
from slicecli.nullmodel import BackgroundModel, drop_two_smallest


@dataclass
class Fit:
    model: BackgroundModel
    n: int
    ks: float  # KS distance of the fitted model
    ks_default: float  # KS distance of SPEC section 4's constants
    sse: float
    bin_deg: float


def sample(model: BackgroundModel, size: int, rng) -> np.ndarray:
    """Draw thetas from a background model by inverse-CDF sampling (tests, simulations)."""
    u = rng.random(size)
    a = model.x1 * model.y1 / model.int0  # Q(x1)
    t = np.empty(size)
    flat = u < a
    t[flat] = u[flat] * model.int0 / model.y1
    # linear part: Q(t) = (x1 y1 + (y1 + k t + b)(t - x1)/2) / int0 = u
    # with s = t - x1 and the line y1 + k s:  y1 s + k s^2 / 2 = (u - a) int0
    c = (u[~flat] - a) * model.int0
    k, y1 = model.k, model.y1
    disc = np.maximum(y1 * y1 + 2 * k * c, 0.0)
    s = (-y1 + np.sqrt(disc)) / k
    t[~flat] = np.minimum(model.x1 + s, model.x0)
    return t


def ks_distance(theta, model: BackgroundModel) -> float:
    """sup |F_n - Q| over the sample (two-sided, evaluated on both sides of every jump)."""
    t = np.sort(np.asarray(theta, float))
    n = len(t)
    q = model.cdf(t)
    hi = np.arange(1, n + 1) / n - q
    lo = q - np.arange(0, n) / n
    return float(max(hi.max(), lo.max()))


def _shape(centers, x1, x0):
    """(..., bins) model shape with h = 1 for broadcast x1, x0."""
    c = centers
    x1 = np.asarray(x1, float)[..., None]
    x0 = np.asarray(x0, float)[..., None]
    lin = (x0 - c) / (x0 - x1)
    return np.where(c < x1, 1.0, np.where(c < x0, lin, 0.0))


def fit(theta, *, bin_deg: float = 2.0, name: str = "calibrated", description: str = "") -> Fit:
    """Least-squares fit of the flat-then-linear density to a histogram of ``theta`` (deg)."""
    from scipy.optimize import minimize

    t = np.asarray(theta, float)
    t = t[np.isfinite(t)]
    if len(t) < 20:
        raise SlicecliError(f"only {len(t)} slice errors to fit; need at least 20 (more than a few thousand "
                            "for a useful model)")
    edges = np.arange(0.0, 180.0 + bin_deg / 2, bin_deg)
    dens, edges = np.histogram(np.clip(t, 0.0, 180.0), bins=edges, density=True)
    centers = (edges[:-1] + edges[1:]) / 2

    def best_h(x1, x0):
        m = _shape(centers, x1, x0)
        mm = (m * m).sum(-1)
        h = np.where(mm > 0, (m * dens).sum(-1) / np.where(mm > 0, mm, 1.0), 0.0)
        sse = ((h[..., None] * m - dens) ** 2).sum(-1)
        return h, sse

    g1 = np.arange(1.0, 179.5, 0.5)
    g0 = np.arange(1.5, 180.25, 0.5)
    best = (np.inf, None)
    for x1 in g1:  # one row of the grid at a time: (len(g0), bins) arrays only
        x0 = g0[g0 > x1 + 0.25]
        h, sse = best_h(x1, x0)
        i = int(np.argmin(sse))
        if sse[i] < best[0]:
            best = (float(sse[i]), (x1, float(x0[i])))
    x1, x0 = best[1]

    def obj(p):
        a, b = p
        if not (0.0 < a < b <= 180.0):
            return np.inf
        return float(best_h(a, b)[1])

    res = minimize(obj, [x1, x0], method="Nelder-Mead", options={"xatol": 1e-3, "fatol": 1e-12, "maxiter": 2000})
    if np.isfinite(res.fun) and res.fun <= best[0]:
        x1, x0 = (float(v) for v in res.x)
    h, sse = best_h(x1, x0)
    h = float(h)
    if not h > 0:
        raise SlicecliError("the fitted flat height is not positive; the thetas do not look like a "
                            "flat-then-decreasing density")
    x2 = x1 + 0.9 * (x0 - x1)
    model = BackgroundModel(x1=x1, y1=h, x2=x2, y2=0.1 * h, name=name, description=description)
    return Fit(model=model, n=len(t), ks=ks_distance(t, model), ks_default=ks_distance(t, BackgroundModel.default()),
               sse=float(sse), bin_deg=bin_deg)


def null_thetas(loc_csv, *, use_all: bool = False):
    """Thetas of ``LOC.slices.csv`` next to ``loc_csv`` (wrong-reference pairs unless ``use_all``).

    Returns ``(theta array, n_pairs)``.
    """
    import pandas as pd

    from slicecli.localize.conf import output_paths
    from slicecli.formats import read_text_table

    loc_csv = Path(loc_csv)
    slices_csv = output_paths(loc_csv)["slices"]
    lh, lrows, _, lline = read_text_table(loc_csv, kind="localization CSV")
    sh, srows, _, sline = read_text_table(slices_csv, kind="slices CSV")
    for c in ("query_id", "theta"):
        if c not in sh:
            raise SlicecliError(f"missing column {c}", path=slices_csv, line=sline)
    if not srows:
        raise SlicecliError("no data rows", path=slices_csv)
    sl = pd.DataFrame([r for r in srows if len(r) == len(sh)], columns=sh)
    if len(sl) != len(srows):
        raise SlicecliError("rows with a wrong number of fields", path=slices_csv)
    if "ref_id" not in sl.columns:
        sl["ref_id"] = ""
    if not use_all:
        need = [c for c in ("query_id", "ref_id", "positive") if c not in lh]
        if need:
            raise SlicecliError(f"missing column(s) {', '.join(need)}: cannot tell the wrong references "
                                "(localize on images writes them; or pass --all)", path=loc_csv, line=lline)
        loc = pd.DataFrame([r for r in lrows if len(r) == len(lh)], columns=lh)
        wrong = loc[loc["positive"].str.lower() == "false"][["query_id", "ref_id"]].drop_duplicates()
        if wrong.empty:
            raise SlicecliError("no pair with a wrong reference (positive = false); run localize on "
                                "`make-pairs --mode random` pairs, or pass --all", path=loc_csv)
        sl = sl.merge(wrong, on=["query_id", "ref_id"], how="inner")
        if sl.empty:
            raise SlicecliError(f"none of the wrong-reference pairs of {loc_csv} is in {slices_csv}")
    try:
        sl["theta"] = sl["theta"].astype(float)
    except ValueError:
        raise SlicecliError("column theta is not numeric", path=slices_csv) from None
    theta = drop_defining_pair(sl)
    return theta, len(sl[["query_id", "ref_id"]].drop_duplicates())


def drop_defining_pair(slices, keys=("query_id", "ref_id")) -> np.ndarray:
    """Thetas of a slices table without the two smallest of each pair (see the module doc)."""
    keys = [k for k in keys if k in slices.columns]
    group = slices.groupby(keys, sort=False).ngroup().to_numpy()
    return drop_two_smallest(group, slices["theta"].to_numpy(float))


def main(loc_csv, out, *, use_all: bool = False, bin_deg: float = 2.0) -> Fit:
    theta, n_pairs = null_thetas(loc_csv, use_all=use_all)
    what = "all pairs" if use_all else "wrong-reference pairs"
    f = fit(theta, bin_deg=bin_deg, name=f"calibrated-{Path(loc_csv).stem}",
            description=f"least-squares fit ({bin_deg:g}-deg bins) to {len(theta)} slice errors of {n_pairs} "
                        f"{what} of {Path(loc_csv).name}")
    f.model.save(out)
    return f


# --- the re-ranker (``calibrate --rerank``, issue 21) -------------------------------------------

#: LOC.csv columns the re-ranker's calibration reads.
RERANK_NEEDS = ("query_id", "rank", "lg_nfa", "n_inliers", "x", "y", "lat", "lon", "positive")


def run_meta(loc_csv, command: str) -> dict:
    """What a calibration reads of a top-K run's LOC.meta.json: ``tile_size`` (px), ``slices``,
    ``tau``, ``null`` (its background model, None: SPEC 4's), ``heading_from`` and ``mpp`` (the
    tiles' m/px, None where the run does not say); one-line errors
    naming the file, and a run written with ``--filter`` refused (the rejected candidates are
    what a calibration learns from)."""
    import json

    loc_csv = Path(loc_csv)
    meta_p = loc_csv.with_name(loc_csv.stem + ".meta.json")
    try:
        meta = json.loads(meta_p.read_text(encoding="utf-8"))
        st = meta["settings"]
        out = {"tile_size": int(meta["tile_size"]), "slices": int(st["slices"]), "tau": float(st["tau"]),
               "null": st.get("null"), "heading_from": st.get("heading_from", "all")}
        mpp = meta.get("meters_per_pixel")
        out["mpp"] = float(mpp) if isinstance(mpp, (int, float)) and not isinstance(mpp, bool) and mpp > 0 else None
        filtered = bool(st.get("filter"))
    except FileNotFoundError:
        raise SlicecliError("LOC.meta.json not found (the tile size, slice count and OSA settings come from it)",
                            path=meta_p) from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SlicecliError(f"no tile_size / settings.slices / settings.tau ({exc})", path=meta_p) from None
    if filtered:
        raise SlicecliError(f"written with --filter (accepted rows only): {command} needs every candidate; "
                            "localize without --filter", path=loc_csv)
    return out


def read_candidates(loc_csv, retrieval=None):
    """A labelled localization run with several ranks per query: ``(table, tile_size (px),
    slices, tau, mpp (m/px or None))``, all but the table from its LOC.meta.json. With
    ``retrieval`` (its RET.csv), the table gets RET.csv's ``gps_dist_m`` per (query, rank)."""
    from slicecli.report.tables import read_table

    loc_csv = Path(loc_csv)
    numeric = ("rank", "lg_nfa", "n_inliers", "x", "y", "lat", "lon")
    df = read_table(loc_csv, "localization CSV", numeric=numeric)
    miss = [c for c in RERANK_NEEDS if c not in df.columns]
    if miss:
        raise SlicecliError(f"missing column(s) {', '.join(miss)}: calibrate --rerank needs a localization of "
                            f"retrieved candidates (localize --retrieval --topk K) with its truth", path=loc_csv)
    for c in numeric:  # read_table reads empty cells and "nan" as NaN: no candidate's estimate is missing
        bad = df[c].isna().to_numpy()
        if bad.any():
            raise SlicecliError(f"column {c} is not numeric (empty or nan)", path=loc_csv,
                                line=int(np.flatnonzero(bad)[0]) + 2)
    pos = df["positive"].str.lower()
    if not pos.isin(("true", "false")).all():
        raise SlicecliError("column positive must be true or false", path=loc_csv)
    df["positive"] = pos == "true"
    if df["rank"].max() < 2:
        raise SlicecliError("every candidate is rank 1: calibrate --rerank needs several ranks per query "
                            "(localize --retrieval --topk K, K >= 2)", path=loc_csv)
    meta = run_meta(loc_csv, "calibrate --rerank")
    tile, slices, tau, mpp = meta["tile_size"], meta["slices"], meta["tau"], meta["mpp"]
    if retrieval is not None:
        from slicecli.retrieval.outputs import read_gps_distances

        df = df.merge(read_gps_distances(retrieval), on=["query_id", "rank"], how="left")
    from slicecli.report.tables import sidecar_evidence

    df = df.merge(sidecar_evidence(loc_csv), on=["query_id", "ref_id"], how="left")
    return df, tile, slices, tau, mpp


def rerank_main(loc_csv, out, *, radius_m: float | None = None, folds: int = 5, target_precision: float = 0.9,
                z: float = 2.0, retrieval=None, delta: float = 0.1, form: str = "listwise", without=()):
    """Fit the re-ranking posterior (:func:`slicecli.rerank.fit`) on labelled localization runs of
    retrieved candidates (``positive`` = the tile is the query's positive) and write its JSON to
    ``out``. ``loc_csv``: one LOC.csv or a list of them, one per calibration city (with two or
    more the folds are the cities: the out-of-fold numbers say what a new city gets);
    ``retrieval``: the run's RET.csv with GPS (or a list, one per LOC.csv, None entries allowed):
    the GPS distance is then a feature. ``delta``: Learn-then-Test's error level of the
    acceptance threshold; ``form``: the posterior's (``listwise`` or ``logistic``,
    :data:`slicecli.rerank.model.FORMS`); ``without``: feature names left out of the fit (an
    ablation). Returns the :class:`~slicecli.rerank.RerankModel`."""
    import pandas as pd

    from slicecli.rerank import MODEL_FEATURES, RADIUS_M, candidate_features, fit as fit_rerank
    from slicecli.rerank.features import OPTIONAL_FEATURES

    unknown = [f for f in without if f not in MODEL_FEATURES]
    if unknown:
        raise SlicecliError(f"unknown feature(s) {', '.join(unknown)} in --without: the features are "
                            f"{', '.join(MODEL_FEATURES)}")

    locs = [loc_csv] if isinstance(loc_csv, (str, Path)) else list(loc_csv)
    rets = retrieval if isinstance(retrieval, (list, tuple)) else [retrieval] * len(locs)
    if len(rets) != len(locs):
        raise SlicecliError(f"{len(rets)} retrieval files for {len(locs)} localization runs: give one per --loc")
    if not 0 < delta < 1:
        raise SlicecliError(f"delta must be in (0, 1), got {delta}")
    from slicecli.rerank.model import check_form

    try:
        check_form(form)
    except ValueError as exc:
        raise SlicecliError(str(exc)) from None
    radius_m = RADIUS_M if radius_m is None else float(radius_m)
    tables, evs, tau0 = [], [], None
    for i, (loc, ret) in enumerate(zip(locs, rets)):
        df, tile, slices, tau, mpp = read_candidates(loc, ret)
        if tau0 is not None and tau != tau0:
            raise SlicecliError(f"tau {tau:g} differs from the first run's {tau0:g}: calibrate runs made alike",
                                path=loc)
        tau0 = tau
        evs.append(candidate_features(df, tile_size=tile, n_slices=slices, tau=tau, radius_m=radius_m, mpp=mpp))
        tables.append(df.assign(_city=f"{i}:{Path(loc).parent.name}/{Path(loc).stem}"))  # names in the summary
    df, ev = pd.concat(tables, ignore_index=True), pd.concat(evs, ignore_index=True)
    feats = [f for f in MODEL_FEATURES if (f not in OPTIONAL_FEATURES or ev[f].notna().all()) and f not in without]
    qkey = (df["_city"] + "\x00" + df["query_id"]).to_numpy()  # one query id may recur in two cities
    if len(locs) < 2 and df["query_id"].nunique() < 2 * folds:
        raise SlicecliError(f"{df['query_id'].nunique()} queries: too few to calibrate with {folds} folds", path=locs[0])
    model = fit_rerank(ev[feats].to_numpy(float), df["positive"].to_numpy(bool), qkey,
                       df["rank"].to_numpy(float), features=feats, folds=folds, target_precision=target_precision,
                       z=z, radius_m=radius_m, tau=tau0, groups=df["_city"].to_numpy() if len(locs) > 1 else None,
                       delta=delta, form=form)
    model.summary["source"] = [str(Path(p).resolve()) for p in locs] if len(locs) > 1 else str(Path(locs[0]).resolve())
    model.save(out)
    return model


# --- the slice-match calibration (``calibrate --match``, issue 30) -------------------------------

#: LOC.poses.csv columns the slice-match calibration reads (the estimator's evidence included).
MATCH_NEEDS = ("query_id", "ref_id", "slice", "heading", "raw_x", "raw_y", "match_logit")


def read_match_evidence(loc_csv) -> dict:
    """One top-K localization run as arrays for :mod:`slicecli.estimators.match`: per pair (P,)
    ``query_id``, ``ref_id``, ``positive``, ``in_tile`` (the camera inside the tile), ``rank``;
    ``camera_xy`` (P, 2) px, ``gt_heading`` (P,) deg; per slice (P, n) ``z``, ``heading`` and
    (P, n, 2) ``raw_xy`` px; and ``tile`` (px), ``tau``, ``null``, ``heading_from`` from
    LOC.meta.json (:func:`run_meta`). The estimator must write ``raw_x, raw_y, match_logit``
    (bev-net does); ``peak`` (P, n) is its ``match_peak`` where the run has one, else None."""
    import pandas as pd

    from slicecli.report.tables import read_table

    loc_csv = Path(loc_csv)
    poses_p = loc_csv.with_name(loc_csv.stem + ".poses.csv")
    df = read_table(loc_csv, "localization CSV", numeric=("rank", "gt_x", "gt_y"))
    miss = [c for c in ("query_id", "ref_id", "rank", "gt_x", "gt_y", "positive") if c not in df.columns]
    if miss:
        raise SlicecliError(f"missing column(s) {', '.join(miss)}: calibrate --match needs a localization of "
                            "retrieved candidates with its truth (localize --retrieval --topk K)", path=loc_csv)
    meta = run_meta(loc_csv, "calibrate --match")
    try:
        ps = pd.read_csv(poses_p, dtype={"query_id": str, "ref_id": str}, keep_default_na=False, na_values=[""])
    except FileNotFoundError:
        raise SlicecliError("LOC.poses.csv not found (the slices' evidence is in it)", path=poses_p) from None
    except (OSError, ValueError, pd.errors.ParserError) as exc:
        raise SlicecliError(f"not a readable CSV ({first_line(exc)})", path=poses_p) from None
    miss = [c for c in MATCH_NEEDS if c not in ps.columns]
    if miss:
        raise SlicecliError(f"missing column(s) {', '.join(miss)}: a run of an older slicecli or an estimator "
                            "without a match logit (bev-net writes them)", path=poses_p)
    for c in ("raw_x", "raw_y", "match_logit", "heading"):
        bad = ~np.isfinite(pd.to_numeric(ps[c], errors="coerce").to_numpy(float))
        if bad.any():
            raise SlicecliError(f"column {c} is empty or not a number (an estimator without a match logit?)",
                                path=poses_p, line=int(np.flatnonzero(bad)[0]) + 2)
    ps = ps.sort_values(["query_id", "ref_id", "slice"], kind="stable")
    sizes = ps.groupby(["query_id", "ref_id"], sort=True).size()
    if sizes.nunique() != 1:
        raise SlicecliError("pairs with different slice counts", path=poses_p)
    n = int(sizes.iloc[0])
    pairs = sizes.index.to_frame(index=False)
    df["positive"] = df["positive"].astype(str).str.lower() == "true"
    pairs = pairs.merge(df[["query_id", "ref_id", "rank", "gt_x", "gt_y", "positive"]], on=["query_id", "ref_id"],
                        how="left", validate="one_to_one")
    if pairs["rank"].isna().any():
        raise SlicecliError("LOC.poses.csv has pairs that LOC.csv does not", path=poses_p)

    def arr(cols):
        return ps[list(cols)].to_numpy(float).reshape(len(pairs), n, len(cols))

    if "gt_heading" not in df.columns:
        raise SlicecliError("missing column gt_heading (the truth of the labels)", path=loc_csv)
    pairs = pairs.merge(df[["query_id", "ref_id", "gt_heading"]], on=["query_id", "ref_id"], how="left")
    gx, gy = pairs["gt_x"].to_numpy(float), pairs["gt_y"].to_numpy(float)
    peak = None
    if "match_peak" in ps.columns:
        pk = pd.to_numeric(ps["match_peak"], errors="coerce").to_numpy(float)
        peak = pk.reshape(len(pairs), n) if np.isfinite(pk).all() else None
    return {"query_id": pairs["query_id"].to_numpy(str), "ref_id": pairs["ref_id"].to_numpy(str),
            "positive": pairs["positive"].to_numpy(bool), "rank": pairs["rank"].to_numpy(float),
            "in_tile": (gx >= 0) & (gx < meta["tile_size"]) & (gy >= 0) & (gy < meta["tile_size"]), "camera_xy": np.stack([gx, gy], axis=1),
            "gt_heading": pd.to_numeric(pairs["gt_heading"], errors="coerce").to_numpy(float),
            "z": arr(["match_logit"])[..., 0], "peak": peak, "heading": arr(["heading"])[..., 0], "raw_xy": arr(["raw_x", "raw_y"]),
            "tile": meta["tile_size"], "tau": meta["tau"], "null": meta["null"], "heading_from": meta["heading_from"]}


def match_main(loc_csv, out, *, angle_deg: float = 10.0, thresholds=None, peak: bool = False):
    """Fit the slice-match calibration (:mod:`slicecli.estimators.match`) on validation cities'
    top-K runs (``loc_csv``: one LOC.csv per city) and write its JSON to ``out``: Platt ``a, c``
    on every slice (right: :func:`~slicecli.estimators.match.right_slices` at ``angle_deg``; with
    ``peak`` the runs' ``match_peak`` as a second feature), then ``match_threshold`` by :func:`~slicecli.estimators.match.choose_threshold` over
    ``thresholds`` (default :data:`~slicecli.estimators.match.THRESHOLDS`) on the cities' NFA
    decisions, re-decided from the runs' own evidence. Returns the calibration."""
    import dataclasses

    from slicecli.estimators.match import (IDENTITY, THRESHOLDS, MatchCalibration, candidate_shares, choose_threshold,
                                           fit_platt, nfa_decisions, right_slices)
    from slicecli.learned.negatives import null_points
    from slicecli.nullmodel import BackgroundModel

    locs = [loc_csv] if isinstance(loc_csv, (str, Path)) else list(loc_csv)
    if not 0 < angle_deg < 180:
        raise SlicecliError(f"the label's angle must be in (0, 180) deg, got {angle_deg}")
    runs = [read_match_evidence(p) for p in locs]
    zs, ys, pks = [], [], []
    for p, r in zip(locs, runs):
        if peak and r["peak"] is None:
            raise SlicecliError("no match_peak in LOC.poses.csv (a run of an older slicecli?): fit without the peak",
                                path=Path(p).with_name(Path(p).stem + ".poses.csv"))
        if not peak:
            r["peak"] = None
        pks.append(None if r["peak"] is None else r["peak"].ravel())
        if not np.isfinite(r["gt_heading"]).all():
            raise SlicecliError("gt_heading is empty or not a number: the labels need the truth", path=p)
        zs.append(r["z"].ravel())
        ys.append(right_slices(r["raw_xy"], r["camera_xy"], r["gt_heading"], r["in_tile"], angle_deg).ravel())
        r["null_xy"] = np.stack([null_points(q, f, r["z"].shape[1], r["tile"])
                                 for q, f in zip(r["query_id"], r["ref_id"])])
        r["null_model"] = BackgroundModel.load(r["null"]) if r["null"] else None
    z, y = np.concatenate(zs), np.concatenate(ys)
    pk = np.concatenate(pks) if peak else None
    a, c, a_peak = fit_platt(z, y, pk)
    names = [f"{Path(p).parent.name}/{Path(p).name}" for p in locs]

    def measure(cal):
        per = {}
        for name, r in zip(names, runs):
            _, acc = nfa_decisions(r["raw_xy"], r["heading"], r["z"], r["null_xy"], cal, peak=r["peak"],
                                   null=r["null_model"],
                                   tau=r["tau"], heading_from=r["heading_from"])
            per[name] = candidate_shares(acc, r["positive"], r["in_tile"], r["rank"])
        mean = {k: float(np.nanmean([v[k] for v in per.values()])) for k in ("positives", "wrong", "tpr", "rotn")}
        return mean, per

    base = MatchCalibration(a=a, c=c, a_peak=a_peak, angle_deg=float(angle_deg), fitted_on=[str(Path(p).resolve()) for p in locs])
    table = []
    for t in (THRESHOLDS if thresholds is None else thresholds):
        mean, per = measure(dataclasses.replace(base, match_threshold=float(t)))
        table.append({"match_threshold": float(t), **mean, "cities": per})
    best = choose_threshold(table)
    u_mean, u_per = measure(IDENTITY)
    p = base.p_match(z, pk)
    cal = dataclasses.replace(base, match_threshold=best["match_threshold"], summary={
        "slices": int(len(z)), "right_share": float(y.mean()),
        "brier_raw": float(np.mean((IDENTITY.p_match(z) - y) ** 2)), "brier": float(np.mean((p - y) ** 2)),
        "chosen": {k: v for k, v in best.items() if k != "cities"}, "chosen_cities": best["cities"],
        "uncalibrated": {**u_mean, "cities": u_per}, "table": [{k: v for k, v in r.items() if k != "cities"}
                                                              for r in table]})
    cal.write(out)
    return cal
