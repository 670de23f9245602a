"""report sweep (the slice-number study): closed-form rows of hand-made runs, slices.csv and the
markdown table, NaN where a run accepts nothing."""
import json
import math

import pandas as pd
import pytest

from slicecli.report.sweep import SWEEP_COLUMNS, markdown, summarise, write


def _run(d, n, lg, err, ori, sec):
    p = d / f"loc-n{n}.csv"
    pd.DataFrame({"query_id": [f"q{i}" for i in range(len(lg))], "lg_nfa": lg, "loc_err_m": err,
                  "ori_err_deg": ori}).to_csv(p, index=False)
    (d / f"loc-n{n}.meta.json").write_text(json.dumps({"summary": {"seconds_per_pair_median": sec}}))
    return p


def test_summarise_write_and_markdown(tmp_path):
    runs = {8: _run(tmp_path, 8, [1.0, -3.0], [3.0, 12.0], [1.0, 1.0], 0.02),
            4: _run(tmp_path, 4, [-1.0, 1.0, -2.0, 0.5], [1.0, 20.0, 5.0, 30.0], [1.0, 2.0, 3.0, 4.0], 0.05),
            12: _run(tmp_path, 12, [1.0], [2.0], [7.0], 0.1)}
    rows = summarise(runs, tau=0.0)
    assert [r["n"] for r in rows] == [4, 8, 12]
    r4, r8, r12 = rows
    assert r4 == pytest.approx({"n": 4, "count": 4, "PoR": 50.0, "loc_mean_m": 14.0, "loc_median_m": 12.5,
                                "loc_mean_accepted_m": 3.0, "ori_median_deg": 2.5, "share_lt10m": 50.0,
                                "share_lt10m_accepted": 100.0, "RoTN": 100.0, "ms_per_query": 50.0})
    # the accepted 12-m result is a negative accepted: FP 1, TN 0
    assert (r8["PoR"], r8["loc_mean_accepted_m"], r8["share_lt10m_accepted"], r8["RoTN"]) == \
        pytest.approx((50.0, 12.0, 0.0, 0.0))
    assert r12["PoR"] == 0.0 and math.isnan(r12["loc_mean_accepted_m"]) and math.isnan(r12["RoTN"])
    out = write(rows, tmp_path)
    lines = out.read_text().splitlines()
    assert lines[0] == ",".join(SWEEP_COLUMNS) and len(lines) == 4
    assert lines[3].split(",")[SWEEP_COLUMNS.index("RoTN")] == ""  # NaN is an empty cell
    back = pd.read_csv(out)
    assert back["loc_mean_m"].tolist() == pytest.approx([14.0, 7.5, 2.0])
    md = markdown(rows)
    assert "| " + " | ".join(SWEEP_COLUMNS) + " |" in md
    assert "| 4 | 4 | 50.00 | 14.00 | 12.50 | 3.00 | 2.50 | 50.00 | 100.00 | 100.00 | 50.00 |" in md
    assert "| 12 | 1 | 0.00 | 2.00 | 2.00 | - |" in md
