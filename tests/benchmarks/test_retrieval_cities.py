"""benchmarks/retrieval_cities.py: retrieval encoders on several cities in one run. On the
committed sample (fast): each row is `slicecli retrieve`'s own metrics (the shipped model's
REFERENCE numbers), the summary rows are the rows' mean and minimum per group, and cached runs
are reused."""
import contextlib
import io
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "benchmarks"))
SAMPLE = REPO / "sample_data" / "vigor_synth"

import retrieval_cities as rc  # noqa: E402


def test_summary_is_the_mean_and_worst_per_group_and_the_time_ratio():
    rows = [{"root": "r", "city": c, "encoder": e, "preset": p, "difficulty": d, "seconds": s,
             "R@1": r1, "R@5": r5, "R@10": 0.0, "R@1%": 0.0, "hit_rate": 0.0}
            for c, p, d, e, s, r1, r5 in [("A", "city", "hard", "base", 10.0, 20.0, 40.0),
                                          ("A", "city", "hard", "new", 15.0, 50.0, 70.0),
                                          ("B", "city", "hard", "base", 20.0, 10.0, 30.0),
                                          ("B", "city", "hard", "new", 20.0, 40.0, 90.0),
                                          ("C", "small", "medium", "base", 4.0, 70.0, 95.0),
                                          ("C", "small", "medium", "new", 2.0, 80.0, 96.0)]]
    s = {(x["preset"], x["difficulty"], x["encoder"]): x for x in rc.summarise(rows, ["base", "new"])}
    hard = s[("city", "hard", "new")]
    assert hard["cities"] == 2 and hard["mean R@1"] == 45.0 and hard["worst R@1"] == 40.0 and hard["worst R@5"] == 70.0
    assert hard["time x base"] == pytest.approx(1.25)  # median of 15/10 and 20/20
    assert s[("all", "all", "new")]["cities"] == 3 and s[("all", "all", "new")]["time x base"] == pytest.approx(1.0)
    assert s[("small", "medium", "base")]["mean R@1"] == 70.0


def test_sample_rows_are_the_retrieve_commands_metrics(tmp_path):
    argv = ["--city", f"{SAMPLE}:SynthB", "--encoder", "pt=retrieval_polar_tiny", "--encoder", "polar=polar",
            "--split", "same_area_test", "--threads", "1", "--work", str(tmp_path), "--json", str(tmp_path / "r.json")]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        res = rc.main(argv)
    rows = {r["encoder"]: r for r in res["rows"]}
    # the shipped model's REFERENCE line (retrieval_polar_tiny.md) and the polar numbers of its card
    assert (rows["pt"]["R@1"], rows["pt"]["R@5"], rows["pt"]["R@1%"]) == (75.0, 100.0, 75.0)
    assert rows["polar"]["R@1"] == pytest.approx(8.33, abs=0.01)
    assert rows["pt"]["queries"] == 12 and rows["pt"]["tiles"] == 144
    assert "| SynthB (vigor_synth) |" in buf.getvalue()
    # cached: the second run reads the files (a deleted metrics file would be rerun)
    before = {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.metrics.json")}
    with contextlib.redirect_stdout(io.StringIO()):
        rc.main(argv)
    assert {p.name: p.stat().st_mtime_ns for p in tmp_path.glob("*.metrics.json")} == before
