"""report summary (``slicecli summary``): closed-form numbers of a hand-made LOC.csv against a
truth file, in m and in px, and a truth file that lacks a query."""
import math

import pytest
from _helpers import run_cli

from slicecli.errors import SlicecliError
from slicecli.formats import LOC_COLUMNS
from slicecli.report.summary import summarize

# query, x, y, heading (tile px, deg), lg NFA, accepted; truth x, y, heading
ROWS = [("q1", 10, 10, 0, -1.0, "true", 10, 14, 10), ("q2", 0, 0, 350, 2.0, "false", 0, 0, 10),
        ("q3", 50, 0, 90, -3.0, "true", 0, 0, 90)]


def _files(d):
    loc, truth = d / "LOC.csv", d / "truth.csv"
    loc.write_text(",".join(LOC_COLUMNS) + "\n" + "".join(
        f"{q},t,{x},{y},{h},{lg},3,0;1;2,{a}\n" for q, x, y, h, lg, a, *_ in ROWS))
    truth.write_text("query_id,x,y,heading\n" + "".join(f"{r[0]},{r[6]},{r[7]},{r[8]}\n" for r in ROWS))
    return loc, truth


def test_summary_closed_form(tmp_path):
    loc, truth = _files(tmp_path)
    s = summarize(loc)
    assert (s["rows"], s["accepted"], s["lg_nfa_median"]) == (3, 2, -1.0) and "errors" not in s
    assert s["accepted_pct"] == pytest.approx(200 / 3)
    s = summarize(loc, truth, meters_per_pixel=0.5)  # errors 2, 0, 25 m; 10, 20, 0 deg
    assert s["unit"] == "m"
    assert s["errors"]["all"] == pytest.approx({"count": 3, "loc_mean": 9.0, "loc_median": 2.0, "ori_mean_deg": 10.0,
                                                "ori_median_deg": 10.0, "share_gt10m": 1 / 3})
    assert s["errors"]["accepted"] == pytest.approx({"count": 2, "loc_mean": 13.5, "loc_median": 13.5,
                                                     "ori_mean_deg": 5.0, "ori_median_deg": 5.0, "share_gt10m": 0.5})
    assert (s["TN"], s["FP"], s["RoTN"]) == (0, 1, 0.0)  # q3 (25 m) accepted
    px = summarize(loc, truth)
    assert px["unit"] == "px" and px["errors"]["all"]["loc_mean"] == pytest.approx(18.0)
    assert math.isnan(px["errors"]["all"]["share_gt10m"]) and "RoTN" not in px


def test_summary_cli_and_unknown_query(tmp_path, capsys):
    loc, truth = _files(tmp_path)
    code, out, err = run_cli(capsys, "summary", "--loc", loc, "--truth", truth, "--mpp", 0.5)
    assert code == 0, err
    assert "3 localizations" in out and "RoTN 0.0 %" in out
    truth.write_text("query_id,x,y,heading\nq1,10,14,10\n")
    with pytest.raises(SlicecliError, match="2 query id"):
        summarize(loc, truth)
