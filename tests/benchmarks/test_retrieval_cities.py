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


def test_an_encoder_spec_carries_the_neighbour_lift(tmp_path):
    """``NAME=WEIGHTS,neighbour_weight=W`` runs retrieve with the lift: the row is that run's
    metrics (the setting recorded there), not the plain encoder's; a bad key stops in one line."""
    import json

    assert rc.parse_encoder("v=retrieval_polar_tiny,neighbour_weight=0.25,neighbour_top=3") == (
        "v", "retrieval_polar_tiny", ["--neighbour-weight", "0.25", "--neighbour-top", "3"])
    assert rc.parse_encoder("v=retrieval_polar_tiny_v2,tta=flip+rot180")[2] == ["--encoder-opt", "tta=flip+rot180"]
    with pytest.raises(SystemExit, match="not KEY=VALUE"):
        rc.parse_encoder("v=retrieval_polar_tiny,topk=3")
    argv = ["--city", f"{SAMPLE}:SynthB", "--encoder", "lift=retrieval_polar_tiny,neighbour_weight=0.25",
            "--split", "same_area_test", "--threads", "1", "--work", str(tmp_path)]
    with contextlib.redirect_stdout(io.StringIO()):
        res = rc.main(argv)
    m = json.loads((tmp_path / "vigor_synth_SynthB_lift.metrics.json").read_text())
    assert m["neighbour_weight"] == 0.25 and res["rows"][0]["R@1"] == m["R@1"]


@pytest.mark.slow
def test_generated_cities_of_both_difficulties_both_shipped_encoders(tmp_path):
    """The benchmark's own shape on freshly generated tiny cities (medium and hard), the two
    shipped retrieval models: a row per city and encoder, the group means over their own cities."""
    import json

    from slicecli import synth
    from slicecli.synth.config import make_config

    specs, diffs = [], ["medium", "hard", "hard"]
    for i, diff in enumerate(diffs):
        conf = make_config("sample", diff, {"world_size_m": 200.0, "panos_per_city": 8, "pano_width": 256,
                                            "pano_height": 128, "seed": 70 + i, "cities": [f"R{i}"]})
        synth.main(conf, tmp_path / f"c{i}", progress=False)
        specs += ["--city", str(tmp_path / f"c{i}")]
    with contextlib.redirect_stdout(io.StringIO()):
        res = rc.main(specs + ["--encoder", "v1=retrieval_polar_tiny", "--encoder", "v2=retrieval_polar_tiny_v2",
                               "--split", "pano_label_balanced.txt", "--threads", "1", "--work", str(tmp_path / "w")])
    assert len(res["rows"]) == 6
    for r in res["rows"]:  # each row is its retrieve run's metrics file
        m = json.loads((tmp_path / "w" / f"c{r['city'][1]}_{r['city']}_{r['encoder']}.metrics.json").read_text())
        assert r["R@1"] == m["R@1"] and r["queries"] == m["queries"] == 8
    hard = next(s for s in res["summary"] if (s["difficulty"], s["encoder"]) == ("hard", "v2"))
    want = [r["R@1"] for r in res["rows"] if r["encoder"] == "v2" and r["difficulty"] == "hard"]
    assert hard["cities"] == 2 and hard["mean R@1"] == pytest.approx(sum(want) / 2) and hard["worst R@1"] == min(want)
