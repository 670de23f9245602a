"""benchmarks/rerank_cities.py's pooled rows: each posterior row over all test cities' selections
together (the reports' posterior_selections.csv), in closed form. A wrong pooled row would
misstate what the re-ranker's calibration is across cities, where one city's ECE is mostly chance."""
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "benchmarks"))

import rerank_cities as rc  # noqa: E402
from slicecli.rerank.model import brier, ece, ece_chance  # noqa: E402


def test_pooled_rows_are_the_selections_of_all_cities_together(tmp_path):
    cities = {"A": [("q1", 0.95, 1, 1), ("q2", 0.85, 0, 1), ("q3", 0.15, 0, 0)],
              "B": [("q4", 0.95, 1, 1), ("q5", 0.55, 1, 0)]}
    for name, sel in cities.items():
        rep = tmp_path / "out" / f"report-{name}-k5"
        rep.mkdir(parents=True)
        lines = ["method,query_id,ref_id,posterior,right,accepted"]
        lines += [f"M,{q},t,{p!r},{r},{a}" for q, p, r, a in sel]
        lines += [f"N,{q},t,0.5,{r},1" for q, _, r, _ in sel]
        (rep / "posterior_selections.csv").write_text("\n".join(lines) + "\n")
    rows = {r["method"]: r for r in rc.pooled(tmp_path / "out", [tmp_path / "A", tmp_path / "B"], 5)}
    assert list(rows) == ["M", "N"]
    m = rows["M"]
    p, y = [0.95, 0.85, 0.15, 0.95, 0.55], [1, 0, 0, 1, 1]
    assert m["city"] == "all 2" and m["SR@1"] == pytest.approx(60.0) and m["accepted %"] == pytest.approx(60.0)
    assert m["precision"] == pytest.approx(100 * 2 / 3)  # q1, q2, q4 accepted; q2 wrong
    # bins: 0.15 (0 right), 0.55 (1), 0.85 (0), 0.95 x2 (2): (0.15 + 0.45 + 0.85 + 2 * 0.05) / 5
    assert m["ECE"] == pytest.approx((0.15 + 0.45 + 0.85 + 0.1) / 5, abs=1e-12) == ece(p, y)
    assert (m["ECE_chance"], m["ECE_p"]) == ece_chance(p, y) and m["Brier"] == brier(p, y)
    assert rows["N"]["SR@1"] == pytest.approx(60.0) and rows["N"]["accepted %"] == 100.0


def test_test_folders_of_the_same_name_are_refused_before_anything_runs(tmp_path):
    """Each test city's report folder and table row are named by its folder: two test folders
    named alike (a/f1, b/f1) would overwrite one report with the other, so they are refused
    before any calibration runs or anything is written."""
    (tmp_path / "a" / "f1").mkdir(parents=True)
    (tmp_path / "b" / "f1").mkdir(parents=True)
    out = tmp_path / "out"
    with pytest.raises(SystemExit, match="distinct names"):
        rc.main(["--calib", str(tmp_path / "a"), "--test", str(tmp_path / "a" / "f1"), str(tmp_path / "b" / "f1"),
                 "--out", str(out)])
    assert not out.exists()
