"""report tables: the fast (pandas C) reader gives the checking reader's table, and falls back to
it for irregular or wrong files."""
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _helpers import consistent_slices
from report.test_studies import MPP, _write

from slicecli.report import ReportConf, ReportInputs, main


def test_big_regular_tables_take_the_fast_reader_and_read_the_same(tmp_path, monkeypatch):
    """Files over FAST_MIN_BYTES go through pandas' C reader when regular; the table equals the
    checking reader's, and anything irregular (spaces to strip, quotes) or wrong (a non-number)
    falls back to it, with its one-line error naming the line."""
    import pandas as pd

    from slicecli.errors import SlicecliError
    from slicecli.report import tables as R

    rows = [f"q{i},t{i},{i * 0.1!r},{-i}.5,true" for i in range(300)]
    p = tmp_path / "t.csv"
    p.write_text("query_id,ref_id,lg_nfa,x,accepted\n" + "\n".join(rows) + "\n\n")
    kw = dict(required=("query_id", "lg_nfa"), numeric=("lg_nfa", "x"))
    slow = R.read_table(p, "T", **kw)
    monkeypatch.setattr(R, "FAST_MIN_BYTES", 0)
    assert R.fast_frame(p) is not None
    pd.testing.assert_frame_equal(R.read_table(p, "T", **kw), slow)
    sub = R.read_table(p, "T", usecols=("query_id", "x"), **{"numeric": ("x",)})
    assert list(sub.columns) == ["query_id", "x"] and sub.x.equals(slow.x)
    spaced = tmp_path / "s.csv"
    spaced.write_text(p.read_text().replace("q7,", " q7 ,"))
    assert R.fast_frame(spaced) is None and R.read_table(spaced, "T", **kw).query_id[7] == "q7"
    bad = tmp_path / "b.csv"
    bad.write_text(p.read_text().replace("t9,0.9", "t9,zero"))
    with pytest.raises(SlicecliError, match=r"b.csv, line 11: column lg_nfa is not a number \('zero'\)"):
        R.read_table(bad, "T", **kw)


def _own_offsets(inp):
    """Rewrite LOC.poses.csv so that each pair has its own camera offset (1, 2, 3, ... px east of
    the truth) and heading error (3, 4, 5, ... deg), and one pair 8 slices instead of 12: a chunk
    that mixed up pairs, or slice counts, would change the step-1 row."""
    import numpy as np
    import pandas as pd
    from _helpers import consistent_slices
    from report.test_studies import CANDS, GT_XY, T

    rows, want = [], {}
    for i, (q, _r, t, *_) in enumerate(CANDS):
        n = 8 if q == "q2" else 12
        p = consistent_slices((GT_XY[0] + 1.0 + i, GT_XY[1]), 13.0 + i, n, np.linspace(20, 60, n))
        want[(q, T[t])] = (1.0 + i, 3.0 + i)
        rows += [(q, k, f"{p[k, 0]:.9f}", f"{p[k, 1]:.9f}", 13.0 + i, T[t]) for k in range(n)]
    pd.DataFrame(rows, columns=["query_id", "slice", "x", "y", "heading", "ref_id"]).to_csv(
        inp.loc.with_name("LOC.poses.csv"), index=False)
    return want


def test_forced_fast_and_chunked_paths_write_the_slow_paths_bytes(tmp_path, monkeypatch):
    """Every table through pandas' C reader (FAST_MIN_BYTES 0), LOC.slices.csv in chunks of 7 rows
    and the step-1 cameras one pair per block: the report's bytes equal the checking reader's, and
    the step-1 row is the closed form of each pair's own offset."""
    import pandas as pd
    from report.test_studies import MPP, POS, T, make_inputs

    from slicecli.report import ReportConf, main, studies, tables

    inp = make_inputs(tmp_path / "in")
    want = _own_offsets(inp)
    slow = main(ReportConf(), inp, tmp_path / "slow")
    fast_reads, checked = [], []
    fast_frame, read_table = tables.fast_frame, tables.read_table

    def spy_fast(path, usecols=None):
        df = fast_frame(path, usecols=usecols)
        if df is not None:
            fast_reads.append(path.name)
        return df

    def spy_read(path, *a, **k):
        checked.append(path.name)
        return read_table(path, *a, **k)

    monkeypatch.setattr(tables, "fast_frame", spy_fast)
    monkeypatch.setattr(tables, "read_table", spy_read)
    monkeypatch.setattr(tables, "FAST_MIN_BYTES", 0)
    monkeypatch.setattr(tables, "SLICES_CHUNK_ROWS", 7)  # 96 rows: 14 chunks
    monkeypatch.setattr(studies, "STEP1_CHUNK", 1)
    fast = main(ReportConf(), inp, tmp_path / "fast")
    assert set(fast_reads) >= {"RET.csv", "RET.queries.csv", "gt.csv", "LOC.csv", "LOC.single.csv", "LOC.poses.csv"}
    # LOC.slices.csv went through the chunked reader: neither fast_frame nor its checking fallback
    assert "LOC.slices.csv" not in fast_reads and "LOC.slices.csv" not in checked
    assert sorted(p.name for p in fast.iterdir()) == sorted(p.name for p in slow.iterdir())
    for p in slow.iterdir():
        assert (fast / p.name).read_bytes() == p.read_bytes(), p.name
    a = pd.read_csv(fast / "accuracy.csv").set_index("method")
    pos = [want[(q, T[t])] for q, t in POS.items() if (q, T[t]) in want]
    assert a.loc["Slice-Loc step1", "loc_mean_m"] == pytest.approx(MPP * sum(o for o, _ in pos) / len(pos), abs=1e-6)
    assert a.loc["Slice-Loc step1", "ori_mean_deg"] == pytest.approx(sum(h for _, h in pos) / len(pos), abs=1e-6)


def test_chunked_slices_and_step1_blocks_keep_each_pair_its_own_numbers(tmp_path, monkeypatch):
    """Per pair, in order (the aggregates of accuracy.csv would not see two pairs swapped):
    slice_thetas through 7-row chunks equals the checking reader's arrays, and step1_errors one
    pair per block equals one block for all and the closed form of each pair's offset."""
    import numpy as np
    from report.test_studies import MPP, make_inputs

    from slicecli.report import studies, tables
    from slicecli.report.inputs import load_inputs

    inp = make_inputs(tmp_path / "in")
    want = _own_offsets(inp)
    d = load_inputs(inp)
    slices = inp.loc.with_name("LOC.slices.csv")
    slow = tables.slice_thetas(slices, d.loc)
    monkeypatch.setattr(tables, "FAST_MIN_BYTES", 0)
    monkeypatch.setattr(tables, "SLICES_CHUNK_ROWS", 7)
    chunked = tables.slice_thetas(slices, d.loc)
    assert len(slow[0]) == 96 and len(slow[2]) == 5 * 10  # 5 wrong pairs, 12 slices less their 2 smallest
    for a, b in zip(slow, chunked):
        np.testing.assert_array_equal(a, b)
    pop = d.loc.reset_index(drop=True)  # every pair, right or wrong: each has its own offset
    poses = tables.read_table(inp.loc.with_name("LOC.poses.csv"), "slice-pose CSV",
                              numeric=("x", "y", "heading"))
    (le1, oe1), _ = studies.step1_errors(pop, poses, MPP)
    monkeypatch.setattr(studies, "STEP1_CHUNK", 1)
    (le, oe), _ = studies.step1_errors(pop, poses, MPP)
    np.testing.assert_array_equal(le, le1)
    np.testing.assert_array_equal(oe, oe1)
    exp = [want[(q, r)] for q, r in zip(pop["query_id"], pop["ref_id"])]
    np.testing.assert_allclose(le, [MPP * o for o, _ in exp], atol=1e-6)
    np.testing.assert_allclose(oe, [h for _, h in exp], atol=1e-6)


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
    from slicecli.report import studies
    from slicecli.report import tables as R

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
    monkeypatch.setattr(studies, "STEP1_CHUNK", 2)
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
    from slicecli.report import tables as R

    rows = [f"q{i},satellite_{i}_{i * 7}.png,{i * 0.37!r},{'true' if i % 3 else 'false'}" for i in range(40)]
    rows[6] = "q6," + "s" * 120 + ",0.5,true"  # a line longer than a block
    clean = "query_id,ref_id,lg_nfa,accepted\n" + "\n".join(rows) + "\n"
    monkeypatch.setattr(R, "_BLOCK", 53)
    p = tmp_path / "t.csv"
    p.write_text(clean)
    assert R._regular(p) == "query_id,ref_id,lg_nfa,accepted" and R.fast_frame(p) is not None
    flaws = [(", ", ","), (" ,", ","), ('"', ""), ("\t,", ",")]
    lines = clean.splitlines(keepends=True)
    for i in range(1, len(lines)):
        for flaw, at in flaws:
            j = lines[i].index(",")
            text = "".join(lines[:i]) + lines[i][:j] + flaw + lines[i][j + len(at):] + "".join(lines[i + 1:])
            p.write_text(text)
            assert R._regular(p) is None, (i, flaw)
        p.write_text("".join(lines[:i]) + ",,,\n" + "".join(lines[i:]))
        assert R.fast_frame(p) is None, (i, "comma-only line")  # found in the parsed table
