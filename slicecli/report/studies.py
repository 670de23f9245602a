"""The report's studies, each a list of table rows (dicts) and notes: retrieved-reference
validation (:func:`validation`, validation.csv), random-reference validation
(:func:`random_validation`) and localization accuracy on the positive references
(:func:`accuracy`, accuracy.csv)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.report.conf import ReportConf, ReportInputs
from slicecli.datasets import positive_half, square_distance, tile_centres
from slicecli.report.inputs import LOC_USED, ReportData
from slicecli.report.metrics import (accuracy_row, candidate_pairs, confusion, most_confident, oracle_rows,
                                     selection_metrics)
from slicecli.report.tables import flags, pair_keys, read_table, sidecar


def _gps(conf: ReportConf, d: ReportData):
    """(top-1 rejected per query id dict, per-(query, rank) ok Series or None, description) or None."""
    import pandas as pd

    retq, ret = d.retq, d.ret
    top1 = None
    how = None
    if conf.gps_radius_m is not None:
        if "top1_gps_dist_m" in retq.columns:
            top1 = dict(zip(retq["query_id"], ~(retq["top1_gps_dist_m"] <= conf.gps_radius_m)))
        elif "gps_dist_m" in ret.columns:
            r1 = ret[ret["rank"] == 1]
            top1 = dict(zip(r1["query_id"], ~(r1["gps_dist_m"] <= conf.gps_radius_m)))
        how = f"rank-1 tile farther than {conf.gps_radius_m:g} m from the GPS fix"
    elif "gps_rejected" in retq.columns:
        top1 = dict(zip(retq["query_id"], flags(retq["gps_rejected"])))
        how = "the retrieval run's gps_rejected flag"
    elif "gps_ok" in ret.columns:
        r1 = ret[ret["rank"] == 1]
        top1 = dict(zip(r1["query_id"], ~flags(r1["gps_ok"])))
        how = "the retrieval run's gps_ok flag of the rank-1 tile"
    if top1 is None:
        return None
    per = None
    index = pd.MultiIndex.from_arrays([ret["query_id"], ret["rank"].astype(int)]) if len(ret) else None
    if conf.gps_radius_m is not None and "gps_dist_m" in ret.columns:
        per = pd.Series((ret["gps_dist_m"] <= conf.gps_radius_m).to_numpy(bool), index=index)
    elif "gps_ok" in ret.columns:
        per = pd.Series(np.asarray(flags(ret["gps_ok"]), bool), index=index)
    return top1, per, how


def in_positive_square(loc, meta: dict, margin_m):
    """``(inside, why)``: per row of ``loc`` (a LOC table with ``x``, ``y`` px) whether the estimate
    lies in the layout's positive square widened by ``margin_m`` (m; L-infinity, the tile frame of
    ``meta``'s ``tile_size`` px at its ``meters_per_pixel``), a (N,) bool array; or ``(None, note)``
    where the check is off (``margin_m`` None: note empty) or cannot be made.

    A reference whose central quarter does not hold the camera is not the positive (SPEC 5.1),
    so an estimate outside it says "wrong tile" even when the localization is meaningful: a
    correctly localized semi-positive is a false positive of the validation (SPEC 6)."""
    if margin_m is None:
        return None, ""
    layout = meta.get("layout") or "vigor"
    half = positive_half(layout)
    if half is None:
        return None, f"+quarter rows omitted: the {layout} layout defines no positive square."
    S, mpp = meta.get("tile_size"), meta.get("meters_per_pixel")
    if not S or not mpp:
        return None, "+quarter rows omitted: LOC.meta.json gives no tile_size and meters_per_pixel."
    d = square_distance(loc["x"].to_numpy(float), loc["y"].to_numpy(float), float(S))
    with np.errstate(invalid="ignore"):
        return d <= half * float(S) + float(margin_m) / float(mpp), ""


def validation(conf: ReportConf, d: ReportData):
    """Rows of validation.csv (list of dicts) and notes. Every row's SR@1 / LS columns are over
    all queries of RET.queries.csv (= the truth's), those without a retrieved tile included; the
    Slice-Loc row (lg NFA) and the posterior@K row (``localize --rerank-model``'s posterior)
    carry the plot's ``"_curve"``."""
    from slicecli.geo import haversine_m
    from slicecli.rerank import select

    import pandas as pd

    notes = []
    loc = d.loc
    pairs = candidate_pairs(loc)  # once for every row's look-up of its pairs
    allq = d.retq["query_id"].to_numpy()
    gt = d.gt.set_index("query_id")
    top = loc[loc["rank"] == 1].copy()
    qids = top["query_id"].to_numpy()
    meta = d.meta or {}
    tlat, tlon = tile_centres(top["ref_id"], meta.get("layout") or "vigor", root=meta.get("root"),
                              city=meta.get("city"), tile_size=meta.get("tile_size"))
    tile_err = haversine_m(tlat, tlon, gt.loc[qids, "lat"].to_numpy(), gt.loc[qids, "lon"].to_numpy())
    sl_acc = top["lg_nfa"].to_numpy() < conf.tau

    def row(method, sel, accepted, **kw):
        return {"method": method, **selection_metrics(sel, loc, allq, accepted, pairs=pairs, **kw)}

    rows = [row("Retrieval", top, np.ones(len(top), bool), err_m=tile_err)]
    gps = _gps(conf, d)
    if gps is None:
        notes.append("No GPS information in the retrieval files: GPS rows omitted "
                     "(retrieve with --gps or --gps-noise-m to get them).")
    else:
        top1_rej, per, how = gps
        g_ok = ~pd.Series(top1_rej, dtype=bool).reindex(qids, fill_value=True).to_numpy(bool)
        notes.append(f"GPS rejection: {how}.")
        rows.append(row("GPS", top, g_ok, err_m=tile_err))
    rows.append(row("Slice-Loc", top, sl_acc, score="lg_nfa"))
    if gps is not None:
        rows.append(row("GPS+Slice-Loc", top, sl_acc & g_ok))
    in_sq, why = in_positive_square(top, meta, conf.quarter_margin_m)
    if in_sq is None:
        if why:
            notes.append(why)
    else:
        rows.append(row("Slice-Loc+quarter", top, sl_acc & in_sq))
        if gps is not None:
            rows.append(row("GPS+Slice-Loc+quarter", top, sl_acc & g_ok & in_sq))
    K = int(loc["rank"].max())
    if K > 1:
        sel = d.nfa_selection(conf.tau)
        rows.append(row(f"Slice-Loc rerank@{K}", sel, sel["lg_nfa"].to_numpy() < conf.tau))
        if gps is not None:
            if per is None:
                notes.append("No per-candidate GPS flag (gps_ok / gps_dist_m in the retrieval CSV): "
                             "GPS+Slice-Loc rerank row omitted.")
            else:
                ok = per.reindex(pd.MultiIndex.from_arrays([loc["query_id"], loc["rank"].astype(int)]),
                                 fill_value=False).to_numpy(bool)
                cand = loc[ok]
                s2 = select(cand, topk=None, rerank=True, tau=conf.tau) if len(cand) else cand.iloc[:0]
                s2 = s2.set_index("query_id")
                has = pd.Index(qids).isin(s2.index)
                s2 = s2.reindex(qids)
                # every candidate GPS-rejected: the rank-1 tile, rejected
                pick = pd.DataFrame({"query_id": qids, "ref_id": np.where(has, s2["ref_id"].to_numpy(object),
                                                                          top["ref_id"].to_numpy(object))})
                accepted = has & (np.where(has, s2["lg_nfa"].to_numpy(float), np.inf) < conf.tau)
                rows.append(row(f"GPS+Slice-Loc rerank@{K}", pick, accepted))
    if K > 1 and d.rerank is not None:  # localize --rerank-model: the calibrated posterior's selection
        rows.append(row(f"Slice-Loc posterior@{K}", d.rerank, flags(d.rerank["rerank_accepted"]), score="posterior"))
    if K > 1:  # report --rerank-model: each model's selection over the candidates, side by side
        for name, picks in posterior_selections(d, d.rerank_models):
            rows.append(row(f"Slice-Loc posterior@{K} {name}", picks, flags(picks["rerank_accepted"]),
                            score="posterior"))
    rows += oracle_rows(loc, allq, K)
    n_out = len(set(allq) - set(qids))
    if n_out:
        notes.append(f"SR@1, LS and oracle columns are over all {len(set(allq))} queries; the {n_out} without a "
                     "retrieved tile count as misses.")
    return rows, notes


def random_validation(conf: ReportConf, paths) -> list:
    """Rows of random_validation.csv, one per random-reference LOC.csv of ``paths`` (its rank-1
    rows; positive = its ``positive`` column, accepted = lg NFA < tau); ``split`` from the run's
    LOC.meta.json (else the file's stem), ``_counts`` = (TP, FP, TN, FN) for report.md."""
    rows = []
    for p in paths:
        p = Path(p)
        loc = read_table(p, "random-reference localization CSV", required=("query_id", "ref_id", "lg_nfa", "positive"),
                         numeric=("lg_nfa", "rank"), usecols=("query_id", "ref_id", "lg_nfa", "positive", "rank"))
        if "rank" in loc.columns:
            loc = loc[loc["rank"] == 1]
        name = p.stem
        meta_p = sidecar(p, ".meta.json")
        if meta_p.exists():
            try:
                sp = json.loads(meta_p.read_text(encoding="utf-8")).get("split")
                if sp:
                    name = Path(str(sp)).stem if ("/" in str(sp) or str(sp).endswith(".txt")) else str(sp)
            except (OSError, ValueError):
                pass
        c = confusion(flags(loc["positive"]), loc["lg_nfa"].to_numpy() < conf.tau)
        rows.append({"split": name, **{k: c[k] for k in ("PoTN", "RoTN", "F1", "Acc")},
                     "_counts": (c["TP"], c["FP"], c["TN"], c["FN"])})
    return rows


STEP1_CHUNK = 8192  # pairs per l1_camera call: ~50 MB per (pairs, 66, 12) float64 temporary


def step1_errors(pop, poses, mpp):
    """((loc_err_m (P,) m, ori_err_deg (P,) deg), None) of the step-1 camera (Slice-Loc without
    outlier removal: :func:`slicecli.osa.l1_camera` of all slices, heading their mean) for the P
    pairs of ``pop`` (needs gt_x, gt_y in tile px, gt_heading in deg), from their rows of
    ``poses`` (LOC.poses.csv); ``mpp``: m per tile px. ``(None, why)`` if a pair has no poses.

    Vectorised: the poses' rows are sorted once by (pair, slice); each pair's rows are then a
    contiguous run, gathered per slice count n as one (pairs, n) index array."""
    import pandas as pd

    from slicecli.osa import l1_camera, mean_heading

    pk = pair_keys(poses["query_id"].to_numpy(), poses["ref_id"].to_numpy())
    codes, uniq = pd.factorize(pk, sort=False)
    sl = poses["slice"].astype(int).to_numpy()
    order = np.lexsort((sl, codes))
    counts = np.bincount(codes, minlength=len(uniq))
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    want = pd.Index(uniq).get_indexer(pair_keys(pop["query_id"].to_numpy(), pop["ref_id"].to_numpy()))
    if (want < 0).any():
        i = int(np.flatnonzero(want < 0)[0])
        return None, f"LOC.poses.csv lacks pair {(pop['query_id'].iloc[i], pop['ref_id'].iloc[i])}: no step-1 row."
    x, y, hd_all = (poses[c].to_numpy(float)[order] for c in ("x", "y", "heading"))
    le = np.full(len(pop), np.nan)
    oe = np.full(len(pop), np.nan)
    gx, gy, gh = (pop[c].to_numpy(float) for c in ("gt_x", "gt_y", "gt_heading"))
    n_of = counts[want]
    blocks = [(n, idx[a:a + STEP1_CHUNK]) for n in np.unique(n_of) for idx in [np.flatnonzero(n_of == n)]
              for a in range(0, len(idx), STEP1_CHUNK)]
    for n, idx in blocks:  # rows are independent: chunks bound the (pairs, candidates, n) temporaries
        rows = start[want[idx]][:, None] + np.arange(n)[None, :]
        xy = np.stack([x[rows], y[rows]], axis=-1)
        hd = hd_all[rows]
        cam = l1_camera(xy, hd)
        h = mean_heading(hd)
        le[idx] = np.hypot(cam[:, 0] - gx[idx], cam[:, 1] - gy[idx]) * mpp
        d = np.abs(h - gh[idx]) % 360.0
        oe[idx] = np.minimum(d, 360.0 - d)
    return (le, oe), None


def accuracy(conf: ReportConf, d: ReportData, inputs: ReportInputs):
    """(rows of accuracy.csv, the population: the localized pairs whose reference is the
    positive, one per query, notes). Read from ``inputs.accuracy_loc`` when given, else from
    ``d.loc``; its sidecars (.single, .poses, .meta.json) give the single-shot and step-1 rows."""
    notes = []
    if inputs.accuracy_loc is not None:
        ap = Path(inputs.accuracy_loc)
        aloc = read_table(ap, "localization CSV", required=("query_id", "ref_id", "lg_nfa", "loc_err_m"),
                          numeric=("lg_nfa", "rank", "loc_err_m", "ori_err_deg", "gt_x", "gt_y", "gt_heading"),
                          usecols=LOC_USED)
        unknown = sorted(set(aloc["query_id"]) - set(d.gt["query_id"]))
        if unknown:
            raise SlicecliError(f"{len(unknown)} query ids of {ap} are not in {inputs.gt} (e.g. {unknown[0]})")
        pos = dict(zip(d.gt["query_id"], d.gt["positive"]))
        aloc["right"] = (aloc["ref_id"] == aloc["query_id"].map(pos)).to_numpy()
        meta_p = sidecar(ap, ".meta.json")
        meta = json.loads(meta_p.read_text(encoding="utf-8")) if meta_p.exists() else {}
        src = ap
    else:
        aloc, meta, src = d.loc, d.meta, Path(inputs.loc)
    pop = aloc[aloc["right"]].drop_duplicates(["query_id", "ref_id"]).reset_index(drop=True)
    n_q = d.gt["query_id"].nunique()
    notes.append(f"Accuracy: {len(pop)} of {n_q} queries have their positive tile among the localized pairs of "
                 f"{src.name} (all its rows whose reference is the positive, any rank).")
    for c in ("ori_err_deg",):
        if c not in pop.columns:
            raise SlicecliError(f"missing column {c}", path=src)
    le, oe = pop["loc_err_m"].to_numpy(float), pop["ori_err_deg"].to_numpy(float)
    lg = pop["lg_nfa"].to_numpy(float)
    N = len(pop)
    acc = lg < conf.tau
    allk = np.ones(N, bool)
    rows = [accuracy_row("Slice-Loc", False, le, oe, allk), accuracy_row("Slice-Loc", True, le, oe, acc)]
    single = read_table(sidecar(src, ".single"), "single-shot CSV", required=("query_id", "ref_id", "score",
                        "loc_err_m", "ori_err_deg"), numeric=("score", "loc_err_m", "ori_err_deg"), optional=True,
                        usecols=("query_id", "ref_id", "score", "loc_err_m", "ori_err_deg"))
    if single is None:
        notes.append(f"{sidecar(src, '.single').name} not found: no single-shot rows.")
    else:
        s = pop[["query_id", "ref_id"]].merge(single, on=["query_id", "ref_id"], how="left")
        if s["score"].isna().all() and s["loc_err_m"].isna().all():
            notes.append("LOC.single.csv has none of the positive pairs: no single-shot rows.")
        elif s["loc_err_m"].isna().any():
            notes.append("LOC.single.csv lacks some positive pairs: no single-shot rows.")
        else:
            sle, soe = s["loc_err_m"].to_numpy(float), s["ori_err_deg"].to_numpy(float)
            rows.append(accuracy_row("single-shot", False, sle, soe, allk))
            rows.append(accuracy_row("single-shot", True, sle, soe, most_confident(s["score"], int(acc.sum()))))
    rows.append(accuracy_row(f"Slice-Loc tau{conf.tau_strict:g}", True, le, oe, lg < conf.tau_strict))
    poses = read_table(sidecar(src, ".poses"), "slice-pose CSV", required=("query_id", "slice", "x", "y", "heading",
                       "ref_id"), numeric=("x", "y", "heading"), optional=True,
                       usecols=("query_id", "slice", "x", "y", "heading", "ref_id"))
    mpp = meta.get("meters_per_pixel")
    if poses is None:
        notes.append(f"{sidecar(src, '.poses').name} not found: no step-1 row.")
    elif mpp is None or not {"gt_x", "gt_y", "gt_heading"} <= set(pop.columns):
        notes.append("no meters_per_pixel (LOC.meta.json) or gt_x/gt_y/gt_heading in LOC.csv: no step-1 row.")
    elif N:
        res, why = step1_errors(pop, poses, float(mpp))
        if res is None:
            notes.append(why)
        else:
            rows.append(accuracy_row("Slice-Loc step1", False, res[0], res[1], allk))
    rows.append(accuracy_row("Slice-Loc step2", False, le, oe, allk))
    return rows, pop, notes


def posterior_selections(d, models) -> list:
    """``[(label, picks)]`` for each re-ranking model: :func:`slicecli.rerank.rerank` over the
    run's candidates (LOC.csv, its sidecars' evidence, RET.csv's GPS distance), the selected row
    per query (``query_id``, ``ref_id``, ``posterior``, ``rerank_accepted``). Labels say whether
    the model uses the GPS fix ("with GPS" / "without GPS"), and the model file where two share one."""
    if not models:
        return []
    from slicecli.rerank import RerankModel, rerank
    from slicecli.report.tables import sidecar_evidence

    meta = d.meta or {}
    loc_p = Path(d.loc_path)
    if (meta.get("settings") or {}).get("filter"):
        raise SlicecliError("written with --filter (accepted rows only): --rerank-model re-ranks all candidates; "
                            "localize without --filter", path=loc_p)
    cols = ("query_id", "ref_id", "rank", "lg_nfa", "n_inliers", "x", "y", "lat", "lon", "retrieval_score")
    cand = read_table(loc_p, "localization CSV", required=cols[:9], numeric=cols[2:], usecols=cols)
    cand = cand.merge(sidecar_evidence(loc_p), on=["query_id", "ref_id"], how="left")
    if "gps_dist_m" in d.ret.columns:
        cand = cand.merge(d.ret[["query_id", "rank", "gps_dist_m"]], on=["query_id", "rank"], how="left")
    loaded = [(Path(m), RerankModel.load(m)) for m in models]
    labels = ["with GPS" if "gps_km" in m.features else "without GPS" for _, m in loaded]
    out = []
    for (path, m), lab in zip(loaded, labels):
        name = lab if labels.count(lab) == 1 else f"{lab} ({path.stem})"
        got = rerank(cand, mode="posterior", model=m, tile_size=meta.get("tile_size"), mpp=meta.get("meters_per_pixel"),
                     n_slices=int((meta.get("settings") or {}).get("slices", 12)))
        out.append((name, got[got["selected"]][["query_id", "ref_id", "posterior", "rerank_accepted"]]))
    return out
