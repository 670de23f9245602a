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
