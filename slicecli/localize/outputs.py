"""The outputs of image localization, written from its journal (:mod:`slicecli.localize.journal`)
after every pair ran:

    LOC.csv            SPEC 5.3 + truth and errors (m, deg) + lat/lon of the estimate
    LOC.slices.csv     per slice: theta, inlier flag (:func:`slicecli.localize.poses.sidecar_path`)
    LOC.poses.csv      SPEC 5.2 slice poses of every pair (``localize --slice-poses`` reruns OSA),
                       with the scene-point truth and each slice's error (m)
    LOC.single.csv     the single-shot baseline's pose, confidence and errors
    LOC.rerank.csv     (``--rerank``) per query the re-ranked candidate (+ sidecar), with its
                       world-coordinate evidence and posterior (:mod:`slicecli.rerank`)
    LOC.meta.json      settings, dataset, counts, timing (``slicecli show`` reads it)
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slicecli.localize.journal import read_records
from slicecli.localize.poses import LocalizationWriter, run_osa, sidecar_path
from slicecli.rerank.features import EVIDENCE_COLUMNS, raw_lg_nfa, slice_score_mean


def _ori_err(a, b):
    d = np.abs(np.asarray(a, float) - np.asarray(b, float)) % 360.0
    return np.minimum(d, 360.0 - d)


#: Pairs per chunk when the outputs are written from the journal (OSA-CVL runs per chunk).
WRITE_CHUNK = 4096


@dataclass
class RunOutputs:
    """What the outputs of one run are written from.

    journal, index: the journal file and where each finished pair's record is in it
    keys:           the (query_id, ref_id) of the pairs to write, in output order
    conf:           the run's settings; split: the split read (its city, queries)
    paths:          :func:`slicecli.localize.conf.output_paths` of the run
    inputs:         what LOC.meta.json records of the inputs: ``root``, ``city``, ``split``,
                    ``pairs`` (the pairs file, or None)
    skipped:        one line per split line or pair skipped; seconds: the run's time so far
    execution:      what the executor did (LOC.meta.json's ``execution``)
    """

    journal: Path
    index: dict
    keys: list
    conf: object
    split: object
    paths: dict
    inputs: dict
    skipped: list = field(default_factory=list)
    seconds: float = 0.0
    execution: dict = field(default_factory=dict)


def write_outputs(run: RunOutputs) -> dict:
    """Write every output from the journal's records of ``run.keys`` (in that order), a chunk of
    :data:`WRITE_CHUNK` pairs at a time: OSA-CVL per chunk (pairs are independent), rows
    appended to the temporary outputs, all renamed into place together at the end. Memory holds
    one chunk of records plus a few numbers per pair (for the summary and re-ranking). Returns
    the summary (pairs, accepted, skipped, median error (m), seconds)."""
    import csv

    from slicecli.atomic import atomic_group
    from slicecli.datasets import get_layout
    from slicecli.formats import float_text

    conf, sp, paths, keys = run.conf, run.split, run.paths, run.keys
    info = sp.info
    journal, index, skipped = run.journal, run.index, run.skipped

    class _Q:  # what run_osa / LocalizationWriter need of a query
        def __init__(self, r):
            self.query_id, self.ref_id = r["query_id"], r["ref_id"]
            self.xy, self.heading = np.asarray(r["xy"], float), np.asarray(r["heading"], float)

    layout = get_layout(info.layout)
    shifts = {q.query_id: q.tile_shift for q in sp.queries}

    def latlon(r, x, y, m):
        # x, y are in the pair's tile frame (DReSS-D: shifted by the query's tile_shift)
        return layout.pixel_latlon(info, r["ref_id"], x, y, mpp=m, tile_shift=shifts.get(r["query_id"], (0.0, 0.0)))

    def chunk_rows(records):
        """(queries, OSA results, extra LOC columns, mpp) of one chunk of records."""
        qs = [_Q(r) for r in records]
        res = run_osa(qs, conf.osa)
        mpp = np.array([r.get("mpp") or info.meters_per_pixel for r in records])
        gx = np.array([r["gt_x"] for r in records])
        gy = np.array([r["gt_y"] for r in records])
        gh = np.array([r["gt_heading"] for r in records])
        ex = np.array([r_["xy"][0] for r_ in res])
        ey = np.array([r_["xy"][1] for r_ in res])
        loc_err = np.hypot(ex - gx, ey - gy) * mpp
        ori_err = _ori_err([r_["heading"] for r_ in res], gh)
        lat, lon = zip(*[latlon(r, x, y, m) for r, x, y, m in zip(records, ex, ey, mpp)])
        extra = {"lat": [float_text(v) for v in lat], "lon": [float_text(v) for v in lon],
                 "gt_x": [float_text(v) for v in gx], "gt_y": [float_text(v) for v in gy],
                 "gt_heading": [float_text(v) for v in gh],
                 "loc_err_m": [float_text(v) for v in loc_err], "ori_err_deg": [float_text(v) for v in ori_err],
                 "positive": ["true" if r["positive"] else "false" for r in records],
                 "rank": [str(r["rank"]) for r in records],
                 "retrieval_score": ["" if r["retrieval_score"] is None else float_text(r["retrieval_score"])
                                     for r in records]}
        return qs, res, extra, mpp, loc_err, (np.asarray(lat, float), np.asarray(lon, float))

    spans = [keys[a:a + WRITE_CHUNK] for a in range(0, len(keys), WRITE_CHUNK)]
    n = len(keys)
    lg_nfa, accepted = np.empty(n), np.zeros(n, bool)
    loc_err_all, secs = np.empty(n), np.empty(n)
    ranks = np.empty(n, np.int64)
    # what re-ranking reads of every pair (a few numbers each: the records are not kept)
    cand = {c: np.full(n, np.nan) for c in ("x", "y", "lat", "lon", "n_inliers", "retrieval_score",
                                           *EVIDENCE_COLUMNS)}
    group = [paths["poses"], paths["single"], paths["loc"], sidecar_path(paths["loc"])]
    if conf.rerank:
        group += [paths["rerank"], sidecar_path(paths["rerank"])]
    group.append(paths["meta"])  # last: it is renamed into place after every table
    with atomic_group(group) as tmps, open(journal, "rb") as jfh:
        t_poses, t_single, t_loc, t_side = tmps[:4]
        with open(t_poses, "w", newline="") as fp, open(t_single, "w", newline="") as fs, \
                open(t_loc, "w", newline="") as fo, open(t_side, "w", newline="") as fside:
            wp = csv.writer(fp, lineterminator="\n")
            ws = csv.writer(fs, lineterminator="\n")
            wp.writerow(list(POSES_COLUMNS))
            ws.writerow(["query_id", "ref_id", "x", "y", "heading", "score", "lat", "lon", "loc_err_m", "ori_err_deg",
                         "positive"])
            loc = None
            a = 0
            for span in spans:
                records = read_records(jfh, index, span)
                qs, res, extra, mpp, loc_err, (lat, lon) = chunk_rows(records)
                if loc is None:
                    loc = LocalizationWriter(fo, fside, extra)
                b = a + len(records)
                lg_nfa[a:b] = [float(r_["lg_nfa"]) for r_ in res]
                accepted[a:b] = [bool(r_["accepted"]) for r_ in res]
                loc_err_all[a:b] = loc_err
                secs[a:b] = [r["seconds"] for r in records]
                ranks[a:b] = [r["rank"] for r in records]
                if conf.rerank:
                    cand["x"][a:b] = [r_["xy"][0] for r_ in res]
                    cand["y"][a:b] = [r_["xy"][1] for r_ in res]
                    cand["lat"][a:b], cand["lon"][a:b] = lat, lon
                    cand["n_inliers"][a:b] = [int(np.count_nonzero(r_["inliers"])) for r_ in res]
                    cand["retrieval_score"][a:b] = [np.nan if r["retrieval_score"] is None else r["retrieval_score"]
                                                    for r in records]
                    # the estimator's own evidence (rerank.features): the single shot, the slices' scores
                    for i, (r, m) in enumerate(zip(records, mpp)):
                        if r.get("single") is not None:
                            sg = r["single"]
                            cand["single_lat"][a + i], cand["single_lon"][a + i] = latlon(r, sg["x"], sg["y"], m)
                            cand["single_score"][a + i] = np.nan if sg["score"] is None else float(sg["score"])
                    cand["slice_score_mean"][a:b] = [
                        slice_score_mean(np.array([[np.nan if v is None else float(v) for v in r["score"]]]))[0]
                        for r in records]
                    with_raw = [i for i, r in enumerate(records) if r.get("raw_xy") is not None]
                    if with_raw and len({len(records[i]["raw_xy"]) for i in with_raw}) == 1:
                        lg_raw = raw_lg_nfa(np.array([records[i]["raw_xy"] for i in with_raw], dtype=float),
                                            np.array([records[i]["heading"] for i in with_raw], dtype=float))
                        cand["raw_lg_nfa"][[a + i for i in with_raw]] = lg_raw
                loc.write(qs, res, keep=accepted[a:b].tolist() if conf.osa.filter else None, extra_columns=extra)
                for r, m in zip(records, mpp):
                    wp.writerows(_pose_rows(r, m))
                    if r.get("single") is not None:
                        ws.writerow(_single_row(r, m, latlon))
                a = b
        summary = {"pairs": n, "accepted": int(accepted.sum()), "skipped": len(skipped),
                   "loc_err_m_median": float(np.median(loc_err_all)), "seconds": run.seconds,
                   "seconds_per_pair_median": float(np.median(secs))}
        if conf.rerank:
            ranked = _rerank(conf, info, keys, ranks, lg_nfa, cand, run.inputs.get("pairs"))
            picked = ranked["selected"].to_numpy(bool)
            keep_r = picked & (ranked["rerank_accepted"].to_numpy(bool) if conf.osa.filter else True)
            cols = _rerank_text(ranked)
            with open(tmps[4], "w", newline="") as fo, open(tmps[5], "w", newline="") as fside:
                rer, a = None, 0
                for span in spans:  # OSA-CVL again, chunk by chunk: cheaper than keeping every result
                    qs, res, extra, _, _, _ = chunk_rows(read_records(jfh, index, span))
                    extra = {**extra, **{c: v[a:a + len(qs)] for c, v in cols.items()}}
                    if rer is None:
                        rer = LocalizationWriter(fo, fside, extra)
                    rer.write(qs, res, keep=keep_r[a:a + len(qs)].tolist(), extra_columns=extra)
                    a += len(qs)
            summary["rerank_mode"] = conf.rerank_rule
            summary["rerank_accepted"] = int((ranked["rerank_accepted"].to_numpy(bool) & picked).sum())
            summary["rerank_picks"] = int(picked.sum())
        Path(tmps[-1]).write_text(json.dumps(_meta(run, summary), indent=2) + "\n")
    return summary


def _rerank(conf, info, keys, ranks, lg_nfa, cand, pairs=None):
    """:func:`slicecli.rerank.rerank` over every pair of the run (arrays in ``keys`` order); a
    model using the GPS distance reads it from the pairs file (RET.csv's ``gps_dist_m``)."""
    import pandas as pd

    from slicecli.rerank import RerankModel, rerank

    model = RerankModel.load(conf.rerank_model) if conf.rerank_model else None
    table = pd.DataFrame({"query_id": [k[0] for k in keys], "rank": ranks, "lg_nfa": lg_nfa, **cand})
    if model is not None and "gps_km" in model.features and pairs:
        from slicecli.retrieval.outputs import read_gps_distances

        table = table.merge(read_gps_distances(pairs), on=["query_id", "rank"], how="left")
    return rerank(table, mode=conf.rerank_rule, model=model, tau=conf.osa.tau, min_posterior=conf.min_posterior,
                  tile_size=info.tile_size, mpp=info.meters_per_pixel, n_slices=conf.slicing.n)


def _rerank_text(ranked) -> dict:
    """LOC.rerank.csv's evidence columns (:data:`slicecli.rerank.RERANK_COLUMNS`) as text."""
    from slicecli.formats import float_text
    from slicecli.rerank import RERANK_COLUMNS

    out = {}
    for c in RERANK_COLUMNS:
        v = ranked[c].to_numpy()
        if v.dtype == bool:
            out[c] = ["true" if x else "false" for x in v]
        elif np.issubdtype(v.dtype, np.integer):
            out[c] = [str(int(x)) for x in v]
        else:
            out[c] = ["" if np.isnan(x) else float_text(x) for x in v]
    return out


# LOC.poses.csv: the slice's pose (scene point px, heading deg) and score as the OSA pass used
# them, its depth scene point (px) and error (m); then the estimator's evidence where it has it
# (empty otherwise): raw_x, raw_y, the slice's own point before a no-match replacement (px), and
# match_logit, the estimator's uncalibrated match logit (nats), match_peak, the log share of its
# best cell (estimators.match)
POSES_COLUMNS = ("query_id", "slice", "x", "y", "heading", "ref_id", "score", "scene_x", "scene_y", "slice_err_m",
                 "raw_x", "raw_y", "match_logit", "match_peak")


def _pose_rows(r, m) -> list:
    """LOC.poses.csv rows of one record (:data:`POSES_COLUMNS`; errors in m at ``m`` m/px)."""
    from slicecli.formats import float_text

    rows, sc = [], r["scene"]
    raw, z, pk = r.get("raw_xy"), r.get("match_logit"), r.get("match_peak")
    for k, (p, h) in enumerate(zip(r["xy"], r["heading"])):
        s = r["score"][k]
        if sc is not None:
            e = math.hypot(p[0] - sc[k][0], p[1] - sc[k][1]) * m
            tail = [float_text(sc[k][0]), float_text(sc[k][1]), float_text(e)]
        else:
            tail = ["", "", ""]
        ev = [float_text(raw[k][0]), float_text(raw[k][1])] if raw is not None else ["", ""]
        ev += [float_text(v[k]) if v is not None and v[k] is not None else "" for v in (z, pk)]
        rows.append([r["query_id"], k, float_text(p[0]), float_text(p[1]), float_text(h), r["ref_id"],
                     "" if s is None else float_text(s)] + tail + ev)
    return rows


def _single_row(r, m, latlon) -> list:
    """The LOC.single.csv row of one record: the single-shot pose (px, deg), its lat/lon and its
    errors (m at ``m`` m/px, deg)."""
    from slicecli.formats import float_text

    s = r["single"]
    la, lo = latlon(r, s["x"], s["y"], m)
    return [r["query_id"], r["ref_id"], float_text(s["x"]), float_text(s["y"]),
            float_text(s["heading"]), float_text(s["score"]), float_text(la), float_text(lo),
            float_text(math.hypot(s["x"] - r["gt_x"], s["y"] - r["gt_y"]) * m),
            float_text(float(_ori_err(s["heading"], r["gt_heading"]))),
            "true" if r["positive"] else "false"]


def _meta(run: RunOutputs, summary: dict) -> dict:
    """LOC.meta.json: inputs, the city's scale, settings (flat), summary, execution, skipped."""
    info, pairs = run.split.info, run.inputs.get("pairs")
    return {"root": str(Path(run.inputs["root"]).resolve()), "city": run.inputs["city"],
            "split": str(run.inputs["split"]), "pairs": str(pairs) if pairs else None,
            "meters_per_pixel": info.meters_per_pixel, "meters_per_pixel_source": info.mpp_source,
            "layout": info.layout, "tile_size": info.tile_size, "settings": run.conf.to_dict(), "summary": summary,
            "execution": run.execution or {}, "skipped": run.skipped[:100]}
