"""report tables: the fast (pandas C) reader gives the checking reader's table, and falls back to
it for irregular or wrong files."""
import pytest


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
    for i, (q, r, t, *_) in enumerate(CANDS):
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
