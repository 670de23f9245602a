"""report studies: closed-form validation / accuracy / random-validation numbers of hand-made
tables, through the stage's main. make_inputs builds those tables (tests/report/test_stage.py
uses it too)."""
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _helpers import consistent_slices

from slicecli.geo import haversine_m
from slicecli.report import ACCURACY_COLUMNS, RANDOM_COLUMNS, VALIDATION_COLUMNS, ReportConf, ReportInputs, main
from slicecli.report.inputs import load_inputs
from slicecli.report.studies import in_positive_square, validation

T = {k: f"satellite_{40 + 0.001 * i:.6f}_-74.000000.png" for i, k in enumerate("ABCDEF")}
LAT = {k: 40 + 0.001 * i for i, k in enumerate("ABCDEF")}
POS = {"q1": "A", "q2": "B", "q3": "C", "q4": "D"}
# (query, rank, tile, gps_ok, lg_nfa, loc_err_m)
CANDS = [("q1", 1, "A", True, -5.0, 1.0), ("q1", 2, "E", True, 1.0, 400.0),
         ("q2", 1, "E", True, -2.0, 300.0), ("q2", 2, "B", True, -6.0, 2.0),
         ("q3", 1, "F", False, 2.0, 600.0), ("q3", 2, "E", False, -1.0, 500.0),
         ("q4", 1, "D", True, 0.5, 12.0), ("q4", 2, "F", True, 3.0, 700.0)]
ORI = {"q1": 1.0, "q2": 2.0, "q4": 4.0}  # orientation errors of the positive pairs
MPP = 0.5
GT_XY = (100.0, 120.0)


def _write(p, header, rows):
    p.write_text(header + "\n" + "\n".join(",".join(map(str, r)) for r in rows) + "\n")
    return p


def make_inputs(d: Path, gps=True, poses=True):
    d.mkdir(parents=True, exist_ok=True)
    _write(d / "gt.csv", "query_id,pano,positive,gt_x,gt_y,lat,lon",
           [(q, f"{q}.jpg", T[t], *GT_XY, LAT[t], -74.0) for q, t in POS.items()])
    gcols = ",gps_dist_m,gps_ok" if gps else ""
    _write(d / "RET.csv", "query_id,rank,ref_id,score" + gcols,
           [(q, r, T[t], 1.0 / r) + ((100.0 if ok else 2000.0, "true" if ok else "false") if gps else ())
            for q, r, t, ok, _, _ in CANDS])
    qcols = ",gps_lat,gps_lon,gps_error_m,top1_gps_dist_m,gps_rejected" if gps else ""
    top1 = {q: ok for q, r, t, ok, _, _ in CANDS if r == 1}
    pos_rank = {"q1": 0, "q2": 1, "q3": 7, "q4": 0}
    _write(d / "RET.queries.csv", "query_id,positive,pos_rank,hit_rank" + qcols,
           [(q, T[t], pos_rank[q], pos_rank[q]) + ((40, -74, 50, 100.0 if top1[q] else 2000.0,
                                                     "false" if top1[q] else "true") if gps else ())
            for q, t in POS.items()])
    loc = []
    for q, r, t, _ok, lg, err in CANDS:
        right = POS[q] == t
        loc.append((q, T[t], 0, 0, 0, lg, 3, "0;1;2", "true" if lg < 0 else "false", 0, 0, *GT_XY, 10.0, err,
                    ORI.get(q, 50.0) if right else 90.0, "true" if right else "false", r, 1.0 / r))
    _write(d / "LOC.csv", "query_id,ref_id,x,y,heading,lg_nfa,n_inliers,inliers,accepted,lat,lon,gt_x,gt_y,"
           "gt_heading,loc_err_m,ori_err_deg,positive,rank,retrieval_score", loc)
    # single-shot: scores 0.9 / 0.1 / 0.5 on the positive pairs, errors 0.5 / 20 / 3 m
    single = {("q1", "A"): (0.9, 0.5), ("q2", "B"): (0.1, 20.0), ("q4", "D"): (0.5, 3.0)}
    _write(d / "LOC.single.csv", "query_id,ref_id,x,y,heading,score,lat,lon,loc_err_m,ori_err_deg,positive",
           [(q, T[t], 0, 0, 0, single.get((q, t), (0.0, 0))[0], 0, 0, single.get((q, t), (0, 99.0))[1], 5.0,
             "true" if POS[q] == t else "false") for q, r, t, *_ in CANDS])
    if poses:  # consistent slices around a camera 2 px east of the truth, heading 3 deg off
        rows = []
        for q, _r, t, *_ in CANDS:
            cam = (GT_XY[0] + 2.0, GT_XY[1])
            p = consistent_slices(cam, 13.0, 12, np.linspace(20, 60, 12))
            for k in range(12):
                rows.append((q, k, f"{p[k, 0]:.9f}", f"{p[k, 1]:.9f}", 13.0, T[t], 0, "", "", ""))
        _write(d / "LOC.poses.csv", "query_id,slice,x,y,heading,ref_id,score,scene_x,scene_y,slice_err_m", rows)
        (d / "LOC.meta.json").write_text(json.dumps({"meters_per_pixel": MPP, "split": "same_area_test",
                                                     "city": "X", "settings": {}}))
    rng = np.random.default_rng(0)
    _write(d / "LOC.slices.csv", "query_id,ref_id,slice,theta,inlier,accepted",
           [(q, T[t], k, f"{rng.uniform(0, 130):.3f}", "true" if k < 3 else "false", "false")
            for q, r, t, *_ in CANDS for k in range(12)])
    return ReportInputs(retrieval=d / "RET.csv", loc=d / "LOC.csv", gt=d / "gt.csv")


def _rows(path, key="method"):
    df = pd.read_csv(path)
    return {r[key] + (f"/{r['filtered']}" if "filtered" in df.columns else ""): r for _, r in df.iterrows()}


def _check(row, **want):
    for k, v in want.items():
        if v is None:
            assert math.isnan(row[k]), (k, row[k])
        else:
            assert row[k] == pytest.approx(v, abs=1e-3), (row["method"], k)


def test_validation_closed_form(tmp_path):
    out = main(ReportConf(), make_inputs(tmp_path / "in"), tmp_path / "rep")
    assert list(pd.read_csv(out / "validation.csv").columns) == VALIDATION_COLUMNS
    v = _rows(out / "validation.csv")
    assert list(v) == ["Retrieval", "GPS", "Slice-Loc", "GPS+Slice-Loc", "Slice-Loc rerank@2",
                       "GPS+Slice-Loc rerank@2", "oracle@2", "oracle-loc@2"]
    d = {q: float(haversine_m(LAT[t], -74.0, LAT[POS[q]], -74.0)) for q, r, t, *_ in CANDS if r == 1}
    _check(v["Retrieval"], TP=2, FP=2, TN=0, FN=0, PoTN=None, RoTN=0, F1=None, Acc=50, **{"R@1": 50},
           avg_m=np.mean(list(d.values())))
    _check(v["GPS"], TP=2, FP=1, TN=1, FN=0, PoTN=100, RoTN=50, F1=200 / 3, Acc=75, **{"R@1": 200 / 3},
           avg_m=(d["q1"] + d["q2"] + d["q4"]) / 3)
    _check(v["Slice-Loc"], TP=1, FP=1, TN=1, FN=1, PoTN=50, RoTN=50, F1=50, Acc=50, **{"R@1": 50}, avg_m=150.5)
    _check(v["GPS+Slice-Loc"], TP=1, FP=1, TN=1, FN=1, avg_m=150.5)
    _check(v["Slice-Loc rerank@2"], TP=2, FP=1, TN=0, FN=1, PoTN=0, RoTN=0, F1=0, Acc=50, **{"R@1": 200 / 3},
           avg_m=503 / 3)
    # GPS first: q3 has no candidate left -> its rank-1 tile, rejected (TN)
    _check(v["GPS+Slice-Loc rerank@2"], TP=2, FP=0, TN=1, FN=1, PoTN=50, RoTN=100, F1=200 / 3, Acc=75,
           **{"R@1": 100}, avg_m=1.5)
    # over all 4 queries: SR@1 = right selections, LS = accepted within 10 / 5 m (Retrieval/GPS: the
    # tile centre, 0 m from the camera on the positive tiles of this table)
    for m, sr, ls10, ls5 in (("Retrieval", 50, 50, 50), ("GPS", 50, 50, 50), ("Slice-Loc", 50, 25, 25),
                             ("GPS+Slice-Loc", 50, 25, 25), ("Slice-Loc rerank@2", 75, 50, 50),
                             ("GPS+Slice-Loc rerank@2", 75, 50, 50)):
        _check(v[m], **{"SR@1": sr, "LS@10m": ls10, "LS@5m": ls5})
    # positive in the top 2: q1, q2, q4; a candidate within 10 m: q1 (1 m), q2 (2 m), not q4 (12 m)
    _check(v["oracle@2"], TP=None, avg_m=None, **{"SR@1": 75, "LS@10m": None, "LS@5m": None})
    _check(v["oracle-loc@2"], TP=None, **{"R@1": None, "SR@1": None, "LS@10m": 50, "LS@5m": 50})
    md = (out / "report.md").read_text()
    assert "| Retrieval | 2 | 2 | 0 | 0 | - | 0.00 | - |" in md
    assert "| oracle@2 | - | - | - | - | - | - | - | - | - | - | 75.00 | - | - |" in md
    assert "![precision against accepted share](precision_share.png)" in md
    assert "Paper (VIGOR Chicago, Sample4Geo top-1) — not our results" in md
    for f in ("nfa_vs_error.png", "theta_hist.png", "recall.png", "precision_share.png"):
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _square_inputs(d: Path, layout="vigor"):
    """make_inputs with a 640-px tile frame: q1's accepted positive estimated 1.5 px beyond its
    central quarter's east edge, q2's accepted wrong tile 2.5 px beyond it."""
    inp = make_inputs(d)
    loc = pd.read_csv(inp.loc, dtype={"inliers": str})
    loc["x"], loc["y"] = 320.0, 320.0
    loc.loc[(loc["query_id"] == "q1") & (loc["rank"] == 1), "x"] = 320 + 160 + 1.5
    loc.loc[(loc["query_id"] == "q2") & (loc["rank"] == 1), "y"] = 320 - 160 - 2.5
    loc.to_csv(inp.loc, index=False)
    meta = json.loads((d / "LOC.meta.json").read_text())
    (d / "LOC.meta.json").write_text(json.dumps({**meta, "tile_size": 640, "layout": layout}))
    return inp


@pytest.mark.parametrize("margin_m, want", [(1.0, dict(TP=1, FP=0, TN=2, FN=1)),  # 2 px: q1 in, q2 out
                                            (0.0, dict(TP=0, FP=0, TN=2, FN=2)),  # both out
                                            (1.5, dict(TP=1, FP=1, TN=1, FN=1))])  # 3 px: both in
def test_quarter_rows_closed_form(tmp_path, margin_m, want):
    """A rank-1 reference is validated iff accepted and its estimate lies in the central quarter
    widened by the margin (MPP 0.5 m/px): a wrong count here means the square is not the
    positive's (S/4 about the centre, L-infinity) or the margin is not in metres."""
    rows, notes = validation(ReportConf(quarter_margin_m=margin_m), load_inputs(_square_inputs(tmp_path / "in")))
    v = {r["method"]: r for r in rows}
    _check(v["Slice-Loc"], TP=1, FP=1, TN=1, FN=1)  # the paper's row does not move
    _check(v["Slice-Loc+quarter"], **want)
    _check(v["GPS+Slice-Loc+quarter"], **want)  # q3's rank 1, GPS-rejected, is not accepted anyway
    assert list(v)[4:6] == ["Slice-Loc+quarter", "GPS+Slice-Loc+quarter"]


def test_quarter_rows_only_where_the_layout_has_a_square(tmp_path):
    xy = pd.DataFrame({"x": [320.0, 481.0], "y": [320.0, 320.0]})
    meta = {"tile_size": 640, "meters_per_pixel": 0.5}
    inside, why = in_positive_square(xy, {**meta, "layout": "vigor"}, 0.0)
    assert inside.tolist() == [True, False] and why == ""
    for layout in ("dress-d", "table"):  # each query its own tile / the nearest centre: no square
        inside, why = in_positive_square(xy, {**meta, "layout": layout}, 1.0)
        assert inside is None and f"the {layout} layout defines no positive square" in why
    assert in_positive_square(xy, {"layout": "vigor"}, 1.0)[0] is None, "no tile size: no square"
    assert ReportConf().quarter_margin_m == 0.0, "the margin docs/learned.md's rule chose"
    rows, notes = validation(ReportConf(quarter_margin_m=None), load_inputs(_square_inputs(tmp_path / "v")))
    assert "Slice-Loc+quarter" not in {r["method"] for r in rows} and not any("+quarter" in n for n in notes)


def test_query_columns_count_queries_without_retrieval(tmp_path):
    """q3 retrieved nothing (a GPS restrict): it stays in the SR@1 / LS / oracle denominator."""
    inp = make_inputs(tmp_path / "in")
    for p in (inp.retrieval, inp.loc):
        lines = p.read_text().splitlines(keepends=True)
        p.write_text("".join(ln for ln in lines if not ln.startswith("q3,")))
    rows, notes = validation(ReportConf(), load_inputs(inp))  # the rows alone: no plots to draw
    v = {r["method"]: r for r in rows}
    _check(v["Retrieval"], TP=2, FP=1, **{"SR@1": 50, "LS@10m": 50})  # 2 of 4, not 2 of 3
    _check(v["Slice-Loc rerank@2"], **{"SR@1": 75, "LS@10m": 50})
    _check(v["oracle@2"], **{"SR@1": 75})
    assert any("the 1 without a retrieved tile count as misses" in n for n in notes)


def test_gps_radius_override(tmp_path):
    out = main(ReportConf(gps_radius_m=50.0), make_inputs(tmp_path / "in"), tmp_path / "rep")
    _check(_rows(out / "validation.csv")["GPS"], TP=0, FP=0, TN=2, FN=2)  # every tile is 100+ m away


def test_no_gps_rows_without_gps(tmp_path):
    out = main(ReportConf(), make_inputs(tmp_path / "in", gps=False), tmp_path / "rep")
    assert list(_rows(out / "validation.csv")) == ["Retrieval", "Slice-Loc", "Slice-Loc rerank@2", "oracle@2",
                                                   "oracle-loc@2"]
    assert "No GPS information" in (out / "report.md").read_text()


def test_accuracy_closed_form(tmp_path):
    out = main(ReportConf(), make_inputs(tmp_path / "in"), tmp_path / "rep")
    assert list(pd.read_csv(out / "accuracy.csv").columns) == ACCURACY_COLUMNS
    a = _rows(out / "accuracy.csv")
    assert list(a) == ["Slice-Loc/False", "Slice-Loc/True", "single-shot/False", "single-shot/True",
                       "Slice-Loc tau-1/True", "Slice-Loc step1/False", "Slice-Loc step2/False"]
    # positive pairs: q1 (rank 1), q2 (rank 2), q4 (rank 1); errors 1, 2, 12 m; lg -5, -6, 0.5
    _check(a["Slice-Loc/False"], count=3, PoS=100, loc_mean_m=5.0, loc_median_m=2.0, ori_mean_deg=7 / 3,
           loc_lt1m=0, loc_lt3m=200 / 3, loc_lt10m=200 / 3, share_gt10m=100 / 3, ori_lt3deg=200 / 3, RoTN=0)
    _check(a["Slice-Loc/True"], count=2, PoS=200 / 3, loc_mean_m=1.5, share_gt10m=0, RoTN=100)
    _check(a["Slice-Loc tau-1/True"], count=2, loc_mean_m=1.5, RoTN=100)
    _check(a["single-shot/False"], count=3, loc_mean_m=23.5 / 3, RoTN=0)
    # the 2 most confident (Slice-Loc's accepted count): q1 (0.9) and q4 (0.5)
    _check(a["single-shot/True"], count=2, loc_mean_m=1.75, RoTN=100)
    _check(a["Slice-Loc step1/False"], count=3, loc_mean_m=2 * MPP, ori_mean_deg=3.0, RoTN=None)
    _check(a["Slice-Loc step2/False"], count=3, loc_mean_m=5.0, RoTN=0)


def test_random_validation(tmp_path):
    d = tmp_path / "r"
    d.mkdir()
    _write(d / "LOCR.csv", "query_id,ref_id,lg_nfa,positive,rank",
           [("a", "t1", -3, "true", 1), ("b", "t2", 1, "true", 1), ("c", "t3", 2, "false", 1),
            ("d", "t4", -1, "false", 1), ("e", "t5", 4, "false", 1)])
    (d / "LOCR.meta.json").write_text(json.dumps({"split": "same_area_train"}))
    inp = make_inputs(tmp_path / "in")
    inp.random_loc = [d / "LOCR.csv"]
    out = main(ReportConf(), inp, tmp_path / "rep")
    df = pd.read_csv(out / "random_validation.csv")
    assert list(df.columns) == RANDOM_COLUMNS
    r = df.iloc[0]
    # TP 1, FN 1, TN 2, FP 1
    assert r["split"] == "same_area_train"
    assert (r["PoTN"], r["RoTN"], r["Acc"]) == pytest.approx((200 / 3, 200 / 3, 60.0), abs=1e-3)
    assert r["F1"] == pytest.approx(200 / 3, abs=1e-3)


def test_posterior_rerank_row_from_the_rerank_sidecar(tmp_path):
    """A run localized with --rerank-model (LOC.meta.json's summary says rerank_mode posterior)
    gets a 'Slice-Loc posterior@2' row from LOC.rerank.csv: q1 -> A (0.9, accepted), q2 -> B
    (0.8, accepted), q3 -> F (0.1, rejected, wrong), q4 -> D (0.4, rejected, right). SR@1 = 3/4;
    LS@10m = LS@5m = 2/4 (q1 1 m, q2 2 m); TP 2, FP 0, TN 1, FN 1. Without the summary entry (an
    nfa-rule sidecar) there is no such row."""
    d = tmp_path / "in"
    inputs = make_inputs(d)
    rows = [("q1", T["A"], 0.9, "true"), ("q2", T["B"], 0.8, "true"), ("q3", T["F"], 0.1, "false"),
            ("q4", T["D"], 0.4, "false")]
    _write(d / "LOC.rerank.csv", "query_id,ref_id,posterior,rerank_accepted", rows)
    main(ReportConf(), inputs, tmp_path / "plain")
    assert not any("posterior" in k for k in _rows(tmp_path / "plain" / "validation.csv"))
    meta = json.loads((d / "LOC.meta.json").read_text())
    (d / "LOC.meta.json").write_text(json.dumps({**meta, "summary": {"rerank_mode": "posterior"}}))
    main(ReportConf(), inputs, tmp_path / "out")
    v = _rows(tmp_path / "out" / "validation.csv")["Slice-Loc posterior@2"]
    assert (v["TP"], v["FP"], v["TN"], v["FN"]) == (2, 0, 1, 1)
    assert (v["SR@1"], v["LS@10m"], v["LS@5m"]) == (75.0, 50.0, 50.0)


@pytest.mark.parametrize("bad", [-1.0, True, "1", float("nan")])
def test_quarter_margin_must_be_metres(bad):
    from slicecli.errors import SlicecliError

    with pytest.raises(SlicecliError, match="quarter_margin_m must be a number of metres >= 0"):
        ReportConf(quarter_margin_m=bad)
