"""benchmarks/estimator_cities.py: estimators on several cities in one run. On the committed
sample's two cities (fast) and on five generated tiny cities (slow): the per-city rows are the
runs' own numbers, the mean and worst rows are their mean and extreme, and cached runs are reused."""
import contextlib
import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "benchmarks"))
SAMPLE = REPO / "sample_data" / "vigor_synth"

import estimator_cities as ec  # noqa: E402


def _check(results: dict, text: str, names, groups=None, quarter=False):
    """``groups``: {difficulty: [city, ...]} the benchmark should also summarise."""
    for per in results.values():
        for n in names:
            m = per[n]
            if m["TP"] + m["FN"]:
                assert m["top1_TPR"] == pytest.approx(100 * m["TP"] / (m["TP"] + m["FN"])), "TPR = TP / (TP + FN)"
                if quarter:
                    assert m["top1_TPR_quarter"] <= m["top1_TPR"], "+quarter accepts a subset of the accepted"
            if quarter:
                assert m["FP_quarter"] <= m["FP"], "+quarter accepts a subset of the accepted"
            assert ("top1_RoTN_quarter" in m) == quarter, "+quarter columns exactly when asked for"
    assert ("| TPR+q |" in text) == quarter
    lines = [ln for ln in text.splitlines() if ln.startswith("| **")]
    assert len(lines) == 2 * len(names) * (1 + len(groups or {})), "a mean and a worst row per estimator and group"
    k = "positives_accepted"
    head = [c.strip() for c in text.splitlines()[0].split("|")]
    col = head.index(next(label for label, key, _ in ec.COLUMNS if key == k))  # its cell in every row
    for g, cities in (groups or {}).items():
        for n in names:
            row = [ln for ln in lines if ln.startswith(f"| **mean {g} ({len(cities)})** | {n} |")]
            assert len(row) == 1, f"the {g} cities' mean row"
            vals = [results[c][n][k] for c in cities]
            cell = row[0].split("|")[col].strip()
            assert (cell == "-" and np.isnan(vals).all()) or float(cell) == pytest.approx(
                float(f"{np.nanmean(vals):.1f}")), f"the {g} mean is over the {g} cities only"
    lines = [ln for ln in lines if ln.startswith(("| **mean** |", "| **worst** |"))]
    for n in names:  # "", city, estimator, then the columns
        vals = [results[c][n][k] for c in results]
        mean = [ln for ln in lines if ln.startswith("| **mean** | " + n + " |")][0].split("|")[col].strip()
        worst = [ln for ln in lines if ln.startswith("| **worst** | " + n + " |")][0].split("|")[col].strip()
        if mean == "-":  # no city has a positive candidate
            assert np.isnan(vals).all()
            continue
        assert float(mean) == pytest.approx(float(f"{np.nanmean(vals):.1f}")), "mean over the cities that have one"
        assert float(worst) == pytest.approx(float(f"{np.nanmin(vals):.1f}")), "worst positives: the lowest city"


def test_cities_under_roots_of_the_same_name_keep_their_own_rows_and_runs(tmp_path):
    """Two roots named ``data`` (as `slicecli synth --out f7921/data` writes them) must not share a
    row or a cached run folder: their labels take the parents' names; a third root keeps its short
    label; the same city given twice is refused."""
    specs = [(tmp_path / "a" / "data", "SynthC"), (tmp_path / "b" / "data", "SynthC"), (tmp_path / "x", "SynthC")]
    assert ec.city_labels(specs) == ["a/data/SynthC", "b/data/SynthC", "x/SynthC"]
    assert ec.city_labels(specs[2:]) == ["x/SynthC"], "a root without a namesake keeps <root name>/<city>"
    with pytest.raises(SystemExit, match="given twice"):
        ec.city_labels([specs[0], (tmp_path / "a" / "b" / ".." / "data", "SynthC")])


def test_two_sample_cities_two_estimators(tmp_path):
    pytest.importorskip("torch")
    out = tmp_path / "r.json"
    args = ["--city", f"{SAMPLE}:SynthA", "--city", f"{SAMPLE}:SynthB", "--estimator", "bev=bev",
            "--estimator", "v1=bev-net:weights=bev_net", "--topk", "2", "--queries", "2", "--workers", "1",
            "--work", str(tmp_path / "w"), "--json", str(out), "--quarter-margin-m", "1"]
    ec.main(args)
    results = json.loads(out.read_text())
    assert set(results) == {"vigor_synth/SynthA", "vigor_synth/SynthB"}
    assert all(results[c][n]["pairs"] == 4 for c in results for n in ("bev", "v1")), "2 queries x top 2"
    loc = tmp_path / "w" / "vigor_synth_SynthB" / "loc2_v1.csv"
    stamp = loc.stat().st_mtime_ns
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        ec.main(args)
    assert loc.stat().st_mtime_ns == stamp, "a finished run is reused, not redone"
    _check(results, buf.getvalue(), ["bev", "v1"], quarter=True)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        ec.main(args + ["--no-quarter", "--json", str(tmp_path / "plain.json")])
    _check(json.loads((tmp_path / "plain.json").read_text()), buf.getvalue(), ["bev", "v1"], quarter=False)


@pytest.mark.slow
def test_five_generated_cities(tmp_path):
    """The benchmark's own shape at N = 5 (the issue's minimum): tiny `sample`-preset cities of
    both difficulties, bev only."""
    from slicecli import synth
    from slicecli.synth.config import make_config

    specs = []
    for i, diff in enumerate(["medium", "hard", "medium", "hard", "easy"]):  # the groups below
        conf = make_config("sample", diff, {"world_size_m": 200.0, "panos_per_city": 6, "pano_width": 256,
                                            "pano_height": 128, "seed": 50 + i, "cities": [f"C{i}"]})
        synth.main(conf, tmp_path / f"c{i}", progress=False)
        specs += ["--city", str(tmp_path / f"c{i}")]
    out = tmp_path / "r.json"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        ec.main(specs + ["--estimator", "bev=bev", "--topk", "2", "--workers", "1", "--work", str(tmp_path / "w"),
                         "--json", str(out)])
    results = json.loads(out.read_text())
    assert len(results) == 5
    diffs = ["medium", "hard", "medium", "hard", "easy"]
    groups = {}
    for i, d in enumerate(diffs):
        groups.setdefault(d, []).append(f"c{i}/C{i}")
    _check(results, buf.getvalue(), ["bev"], groups, quarter=True)  # +quarter columns by default
