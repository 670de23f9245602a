"""report: closed-form validation / accuracy numbers on hand-made tables, bad inputs, end to end."""
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _helpers import consistent_slices, run_cli

from slicecli.geo import haversine_m
from slicecli.report import (ACCURACY_COLUMNS, RANDOM_COLUMNS, VALIDATION_COLUMNS, ReportConf, ReportInputs,
                             accuracy_row, confusion, main, most_confident)

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "vigor_synth"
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
    for q, r, t, ok, lg, err in CANDS:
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
        for q, r, t, *_ in CANDS:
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
                       "GPS+Slice-Loc rerank@2"]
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
    md = (out / "report.md").read_text()
    assert "| Retrieval | 2 | 2 | 0 | 0 | - | 0.00 | - |" in md
    assert "Paper (VIGOR Chicago, Sample4Geo top-1) — not our results" in md
    for f in ("nfa_vs_error.png", "theta_hist.png", "recall.png"):
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_gps_radius_override(tmp_path):
    out = main(ReportConf(gps_radius_m=50.0), make_inputs(tmp_path / "in"), tmp_path / "rep")
    _check(_rows(out / "validation.csv")["GPS"], TP=0, FP=0, TN=2, FN=2)  # every tile is 100+ m away


def test_no_gps_rows_without_gps(tmp_path):
    out = main(ReportConf(), make_inputs(tmp_path / "in", gps=False), tmp_path / "rep")
    assert list(_rows(out / "validation.csv")) == ["Retrieval", "Slice-Loc", "Slice-Loc rerank@2"]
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


def test_pure_helpers():
    c = confusion([True, True, False, False, False], [True, False, True, False, False], [1, 2, 3, 4, 5])
    assert (c["TP"], c["FN"], c["FP"], c["TN"]) == (1, 1, 1, 2) and c["avg_m"] == 2.0
    assert math.isnan(confusion([True], [False], [1])["avg_m"])
    assert most_confident([0.2, 0.9, 0.9, 0.1], 2).tolist() == [False, True, True, False]
    assert most_confident([0.5, 0.5, 0.5], 1).tolist() == [True, False, False]  # ties: earlier first
    r = accuracy_row("x", False, [1.0, 2.0], [0.5, 0.5], [True, True])
    assert math.isnan(r["RoTN"]) and r["loc_lt3m"] == 100.0


def _err(capsys, tmp_path, inp, out=None):
    code, _, e = run_cli(capsys, "report", "--retrieval", inp.retrieval, "--loc", inp.loc, "--gt", inp.gt,
                         "--out", out or tmp_path / "rep")
    assert code == 2, e
    assert len(e.strip().splitlines()) == 1, e
    return e


def test_bad_inputs(tmp_path, capsys):
    inp = make_inputs(tmp_path / "in")
    gt = inp.gt.read_text().splitlines()
    inp.gt.write_text("\n".join(gt[:-1]) + "\n")  # q4 missing from the truth
    e = _err(capsys, tmp_path, inp)
    assert "query ids differ" in e and "gt.csv" in e and "RET.queries.csv" in e
    inp = make_inputs(tmp_path / "in")
    inp.loc.write_text("")
    assert "empty" in _err(capsys, tmp_path, inp) and "LOC.csv" in _err(capsys, tmp_path, inp)
    inp = make_inputs(tmp_path / "in")
    inp.retrieval.write_text(inp.retrieval.read_text().replace("ref_id", "tile", 1))
    e = _err(capsys, tmp_path, inp)
    assert "missing column(s) ref_id" in e and "RET.csv" in e
    inp = make_inputs(tmp_path / "in")
    inp.loc.write_text(inp.loc.read_text().replace(T["E"], T["C"], 1))  # a pair the retrieval never gave
    assert "is not in" in _err(capsys, tmp_path, inp)


def test_failed_report_leaves_previous_one(tmp_path, capsys):
    inp = make_inputs(tmp_path / "in")
    out = main(ReportConf(), inp, tmp_path / "rep")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    inp.gt.write_text("query_id,positive,lat,lon\n")  # header only
    e = _err(capsys, tmp_path, inp, out)
    assert "no data rows" in e
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_end_to_end_sample(tmp_path, capsys):
    common = ["--root", SAMPLE, "--city", "SynthB"]
    ret, loc, gt = tmp_path / "RET.csv", tmp_path / "LOC.csv", tmp_path / "gt.csv"
    steps = [["retrieve", *common, "--encoder", "polar", "--topk", "5", "--gps-noise-m", "200", "--no-progress",
              "--out", ret],
             ["localize", *common, "--retrieval", ret, "--topk", "5", "--estimator", "oracle", "--out", loc],
             ["inspect", *common, "--split", "same_area_test", "--out", gt],
             ["make-pairs", *common, "--mode", "random", "--seed", "1", "--out", tmp_path / "pairs.csv"],
             ["localize", *common, "--pairs", tmp_path / "pairs.csv", "--estimator", "oracle",
              "--out", tmp_path / "LOCR.csv"],
             ["report", "--retrieval", ret, "--loc", loc, "--gt", gt, "--random-loc", tmp_path / "LOCR.csv",
              "--out", tmp_path / "rep"]]
    for s in steps:
        code, _, e = run_cli(capsys, *s)
        assert code == 0, (s[0], e)
    rep = tmp_path / "rep"
    for f in ("validation.csv", "random_validation.csv", "accuracy.csv", "nfa_vs_error.png", "theta_hist.png",
              "recall.png", "report.md"):
        assert (rep / f).stat().st_size > 0, f
    v = pd.read_csv(rep / "validation.csv")
    assert list(v.columns) == VALIDATION_COLUMNS
    assert v["method"].tolist() == ["Retrieval", "GPS", "Slice-Loc", "GPS+Slice-Loc", "Slice-Loc rerank@5",
                                    "GPS+Slice-Loc rerank@5"]
    assert (v[["TP", "FP", "TN", "FN"]].sum(axis=1) == 12).all()
    assert list(pd.read_csv(rep / "accuracy.csv").columns) == ACCURACY_COLUMNS
    r = pd.read_csv(rep / "random_validation.csv")
    assert list(r.columns) == RANDOM_COLUMNS and r["split"].tolist() == ["same_area_test"]


def test_big_regular_tables_take_the_fast_reader_and_read_the_same(tmp_path, monkeypatch):
    """Files over FAST_MIN_BYTES go through pandas' C reader when regular; the table equals the
    checking reader's, and anything irregular (spaces to strip, quotes) or wrong (a non-number)
    falls back to it, with its one-line error naming the line."""
    import pandas as pd

    from slicecli import report as R
    from slicecli.errors import SlicecliError

    rows = [f"q{i},t{i},{i * 0.1!r},{-i}.5,true" for i in range(300)]
    p = tmp_path / "t.csv"
    p.write_text("query_id,ref_id,lg_nfa,x,accepted\n" + "\n".join(rows) + "\n\n")
    kw = dict(required=("query_id", "lg_nfa"), numeric=("lg_nfa", "x"))
    slow = R.read_table(p, "T", **kw)
    monkeypatch.setattr(R, "FAST_MIN_BYTES", 0)
    assert R._fast_frame(p) is not None
    pd.testing.assert_frame_equal(R.read_table(p, "T", **kw), slow)
    sub = R.read_table(p, "T", usecols=("query_id", "x"), **{"numeric": ("x",)})
    assert list(sub.columns) == ["query_id", "x"] and sub.x.equals(slow.x)
    spaced = tmp_path / "s.csv"
    spaced.write_text(p.read_text().replace("q7,", " q7 ,"))
    assert R._fast_frame(spaced) is None and R.read_table(spaced, "T", **kw).query_id[7] == "q7"
    bad = tmp_path / "b.csv"
    bad.write_text(p.read_text().replace("t9,0.9", "t9,zero"))
    with pytest.raises(SlicecliError, match=r"b.csv, line 11: column lg_nfa is not a number \('zero'\)"):
        R.read_table(bad, "T", **kw)


def make_chunky_inputs(d: Path, nq=12, k=3):
    """Report inputs where every pair has its own numbers (camera offset, heading, slice count
    8 or 12, thetas, inlier count, errors, scores): a chunk read or computed against the wrong
    pair changes a table or a plot. Query i has its positive at rank i % 4 + 1 (none at 4)."""
    d.mkdir(parents=True, exist_ok=True)
    tiles = [f"satellite_{40 + 0.0007 * i:.6f}_{-74 - 0.0005 * (i % 5):.6f}.png" for i in range(nq + 6)]
    latlon = {t: (40 + 0.0007 * i, -74 - 0.0005 * (i % 5)) for i, t in enumerate(tiles)}
    qs = [f"q{i:02d}" for i in range(nq)]
    pos = dict(zip(qs, tiles))
    _write(d / "gt.csv", "query_id,pano,positive,gt_x,gt_y,lat,lon",
           [(q, f"{q}.jpg", pos[q], 100, 120, latlon[pos[q]][0] + 1e-5 * i, latlon[pos[q]][1]) for i, q in enumerate(qs)])
    cands = []  # (query, rank, tile, pair index)
    for i, q in enumerate(qs):
        for r in range(1, k + 1):
            cands.append((q, r, pos[q] if r == i % (k + 1) + 1 else tiles[nq + (i + r) % 6], len(cands)))
    dist = {(q, r): 10.0 + 37 * ((j * 5) % 9) for q, r, _, j in cands}
    _write(d / "RET.csv", "query_id,rank,ref_id,score,gps_dist_m,gps_ok",
           [(q, r, t, f"{1 / r - 0.003 * j!r}", dist[q, r], "true" if dist[q, r] <= 200 else "false")
            for q, r, t, j in cands])
    _write(d / "RET.queries.csv", "query_id,positive,pos_rank,hit_rank,gps_lat,gps_lon,gps_error_m,top1_gps_dist_m,"
           "gps_rejected", [(q, pos[q], i % (k + 1) if i % (k + 1) < k else 10 + i, i % (k + 1), 40, -74, 5 + i,
                            dist[q, 1], "true" if dist[q, 1] > 200 else "false") for i, q in enumerate(qs)])
    loc, single, poses, slices = [], [], [], []
    for q, r, t, j in cands:
        right = t == pos[q]
        lg = -3.0 + 0.37 * j - (6.0 if right else 0.0)
        gx, gy, gh = 100 + 0.5 * j, 120 - 0.25 * j, (10 + 3.0 * j) % 360
        err = 0.5 + 1.3 * j if right else 100 + 7.0 * j
        loc.append((q, t, 0, 0, 0, f"{lg!r}", 3, "0;1;2", "true" if lg < 0 else "false", 0, 0, gx, gy, gh,
                    f"{err!r}", f"{0.2 * j!r}", "true" if right else "false", r, f"{1 / r!r}"))
        single.append((q, t, 0, 0, 0, f"{(j * 0.37) % 1!r}", 0, 0, f"{0.3 + 0.11 * j!r}", f"{0.05 * j!r}",
                       "true" if right else "false"))
        n = 8 if int(q[1:]) % 2 else 12
        cam = (gx + 1 + 0.3 * (j % 7), gy - 0.2 * (j % 5))
        p = consistent_slices(cam, 13.0 + 2.1 * j, n, np.linspace(20 + j % 9, 60 + j % 5, n))
        for s in range(n):
            poses.append((q, s, f"{p[s, 0]:.9f}", f"{p[s, 1]:.9f}", f"{(13.0 + 2.1 * j) % 360:.6f}", t, 0, "", "", ""))
            slices.append((q, t, s, f"{(1.7 * j + 9.1 * s) % 130:.3f}", "true" if s < 3 + j % 4 else "false", "false"))
    _write(d / "LOC.csv", "query_id,ref_id,x,y,heading,lg_nfa,n_inliers,inliers,accepted,lat,lon,gt_x,gt_y,"
           "gt_heading,loc_err_m,ori_err_deg,positive,rank,retrieval_score", loc)
    _write(d / "LOC.single.csv", "query_id,ref_id,x,y,heading,score,lat,lon,loc_err_m,ori_err_deg,positive", single)
    _write(d / "LOC.poses.csv", "query_id,slice,x,y,heading,ref_id,score,scene_x,scene_y,slice_err_m", poses)
    _write(d / "LOC.slices.csv", "query_id,ref_id,slice,theta,inlier,accepted", slices)
    (d / "LOC.meta.json").write_text(json.dumps({"meters_per_pixel": MPP, "split": "same_area_test", "city": "X",
                                                 "settings": {}}))
    return ReportInputs(retrieval=d / "RET.csv", loc=d / "LOC.csv", gt=d / "gt.csv", random_loc=[d / "LOC.csv"])


def test_the_chunked_fast_paths_write_the_checking_path_s_report(tmp_path, monkeypatch):
    """Every table through the fast reader (FAST_MIN_BYTES = 0) with its regularity check in
    blocks of 53 bytes (lines cut across blocks, lines longer than a block), the slices sidecar
    in chunks of 11 rows (pairs cut across chunks, categories per chunk), the step-1 camera in
    chunks of 2 pairs: every output byte equals the checking reader's in one piece (what
    SLICECLI_REPORT_SLOW selects), and each chunked path did run in pieces."""
    from slicecli import osa
    from slicecli import report as R

    inp = make_chunky_inputs(tmp_path / "in")
    assert (tmp_path / "in" / "LOC.poses.csv").stat().st_size > 20 * 53
    monkeypatch.setenv("SLICECLI_REPORT_SLOW", "1")
    slow = main(ReportConf(), inp, tmp_path / "slow")
    monkeypatch.delenv("SLICECLI_REPORT_SLOW")
    calls = {"theta_parts": 0, "l1_camera": 0, "regular": 0}

    def counted(name, fn):
        def wrapper(*a, **kw):
            out = fn(*a, **kw)
            calls[name] += 1 if name != "regular" or out is not None else 0
            return out
        return wrapper

    monkeypatch.setattr(R, "FAST_MIN_BYTES", 0)
    monkeypatch.setattr(R, "_BLOCK", 53)
    monkeypatch.setattr(R, "SLICES_CHUNK_ROWS", 11)
    monkeypatch.setattr(R, "STEP1_CHUNK", 2)
    monkeypatch.setattr(R, "_theta_parts", counted("theta_parts", R._theta_parts))
    monkeypatch.setattr(R, "_regular", counted("regular", R._regular))
    monkeypatch.setattr(osa, "l1_camera", counted("l1_camera", osa.l1_camera))
    fast = main(ReportConf(), inp, tmp_path / "fast")
    n_slices = len((tmp_path / "in" / "LOC.slices.csv").read_text().splitlines()) - 1
    loc = pd.read_csv(tmp_path / "in" / "LOC.csv")
    right = loc["positive"].to_numpy(bool)
    n8 = int(right[loc["query_id"].str[1:].astype(int) % 2 == 1].sum())  # odd queries' pairs have 8 slices
    assert calls["theta_parts"] == -(-n_slices // 11)  # one per chunk: the chunked reader took the file
    assert calls["regular"] >= 7  # every table (and the sidecars) passed the blocked check
    assert n8 > 2 and right.sum() - n8 > 2  # several chunks of each slice count
    assert calls["l1_camera"] == -(-n8 // 2) + -(-(right.sum() - n8) // 2)  # chunks of 2 per slice count
    names = sorted(p.name for p in slow.iterdir())
    assert names == sorted(p.name for p in fast.iterdir()) and "theta_hist.png" in names
    for name in names:
        assert (slow / name).read_bytes() == (fast / name).read_bytes(), name


def test_the_blocked_regularity_check_sees_a_flaw_wherever_a_block_cuts(tmp_path, monkeypatch):
    """The fast reader's regularity check reads 53-byte blocks cut at line ends (a line longer
    than a block is read on): a space around a field, a quote, a tab or a comma-only line is
    found at every line of the file, whichever block holds it (a comma-only line by the parsed
    table's check)."""
    from slicecli import report as R

    rows = [f"q{i},satellite_{i}_{i * 7}.png,{i * 0.37!r},{'true' if i % 3 else 'false'}" for i in range(40)]
    rows[6] = "q6," + "s" * 120 + ",0.5,true"  # a line longer than a block
    clean = "query_id,ref_id,lg_nfa,accepted\n" + "\n".join(rows) + "\n"
    monkeypatch.setattr(R, "_BLOCK", 53)
    p = tmp_path / "t.csv"
    p.write_text(clean)
    assert R._regular(p) == "query_id,ref_id,lg_nfa,accepted" and R._fast_frame(p) is not None
    flaws = [(", ", ","), (" ,", ","), ('"', ""), ("\t,", ",")]
    lines = clean.splitlines(keepends=True)
    for i in range(1, len(lines)):
        for flaw, at in flaws:
            j = lines[i].index(",")
            text = "".join(lines[:i]) + lines[i][:j] + flaw + lines[i][j + len(at):] + "".join(lines[i + 1:])
            p.write_text(text)
            assert R._regular(p) is None, (i, flaw)
        p.write_text("".join(lines[:i]) + ",,,\n" + "".join(lines[i:]))
        assert R._fast_frame(p) is None, (i, "comma-only line")  # found in the parsed table
