"""`slicecli locate`: one loose (panorama, tile) pair gives the numbers `localize` gives for that
pair inside its dataset, bit for bit; the table and JSON views; one-line errors."""

import json
import math
from pathlib import Path

import pandas as pd
import pytest
from _helpers import run_cli

from slicecli.datasets.vigor import parse_tile_name

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "vigor_synth"
CITY = "SynthB"
ESTIMATE = ["x", "y", "heading", "lg_nfa", "n_inliers", "inliers", "accepted", "lat", "lon"]


@pytest.fixture(scope="module")
def pair():
    """The first test query of the sample city: panorama, positive tile, its centre, the camera."""
    line = (SAMPLE / "splits" / CITY / "same_area_balanced_test.txt").read_text().splitlines()[0].split()
    pano, tile = line[0], line[1]
    _, lat, lon = pano.split(",")[:3]
    return {"pano": SAMPLE / CITY / "panorama" / pano, "tile": SAMPLE / CITY / "satellite" / tile,
            "centre": parse_tile_name(tile), "camera": (float(lat), float(lon)), "qid": pano.split(",")[0]}


def _loc(path):
    return pd.read_csv(path, dtype={"query_id": str, "ref_id": str, "inliers": str}, keep_default_na=False)


def test_locate_gives_localize_numbers_bitwise(tmp_path, capsys, pair):
    # localize on the dataset with no simulated noise searches +- heading_margin (5 deg) around
    # the panorama's north: locate with a prior 0 and a window 5 is the same search
    ref = tmp_path / "ref.csv"
    code, _, err = run_cli(capsys, "localize", "--root", SAMPLE, "--city", CITY, "--rotation-noise", 0, "--limit", 1,
                           "--estimator", "bev", "--out", ref, "--no-progress")
    assert code == 0, err
    want = _loc(ref).iloc[0]
    assert want.query_id == pair["qid"]
    out = tmp_path / "one"
    lat, lon = pair["centre"]
    code, so, err = run_cli(capsys, "locate", "--pano", pair["pano"], "--tile", pair["tile"], "--mpp", 0.275,
                            "--tile-center", f"{lat!r},{lon!r}", "--heading-prior", 0, "--heading-window", 5,
                            "--camera", "{!r},{!r}".format(*pair["camera"]), "--estimator", "bev", "--out", out,
                            "--json")
    assert code == 0, err
    got = json.loads(so)
    for c in ESTIMATE:
        w = want[c]
        if c == "accepted":
            w = str(w).lower() == "true"
        elif c == "inliers":
            w = str(w)
        assert got[c] == w, f"{c}: locate {got[c]!r} != localize {w!r} (the pipelines differ)"
    # the truth from --camera: the camera's pixel through the projection around the tile centre;
    # the synthetic city placed it through the projection around its origin ~500 m away, whose
    # cos(lat) differs by ~4e-5 relative: ~2e-3 px over the ~40 px offset (and 4 decimals written)
    assert got["gt_x"] == pytest.approx(float(want.gt_x), abs=1e-2)
    assert got["gt_y"] == pytest.approx(float(want.gt_y), abs=1e-2)
    assert got["loc_err_m"] == math.hypot(got["x"] - got["gt_x"], got["y"] - got["gt_y"]) * 0.275
    # metres from the tile centre (256 px tile): x east, y north
    assert got["east_m"] == (got["x"] - 128) * 0.275 and got["north_m"] == (128 - got["y"]) * 0.275
    # --out keeps localize's files and the show figure, and its LOC row is the printed one
    loc = out / "locate-bev.csv"
    for f in ("locate-bev.csv", "locate-bev.poses.csv", "locate-bev.slices.csv", "locate-bev.single.csv",
              "locate-bev.meta.json", "locate-bev.png"):
        assert (out / f).stat().st_size > 0, f
    row = _loc(loc).iloc[0]
    assert [str(row[c]) for c in ESTIMATE] == [str(want[c]) for c in ESTIMATE]
    assert "locate-bev.png" in err


def test_locate_without_geography_or_truth_prints_a_table(tmp_path, capsys, pair, monkeypatch):
    import tempfile

    made = []
    real = tempfile.TemporaryDirectory
    monkeypatch.setattr(tempfile, "TemporaryDirectory", lambda **kw: made.append(real(**kw)) or made[-1])
    code, so, err = run_cli(capsys, "locate", "--pano", pair["pano"], "--tile", pair["tile"], "--mpp", 0.275,
                            "--heading-window", 5, "--json")
    assert code == 0, err
    got = json.loads(so)
    assert got["lat"] is None and got["lon"] is None, "no tile geography: no lat/lon"
    # no camera given: no truth (the heading "truth" would be the prior itself, its "error" the
    # distance to the prior)
    assert all(got[c] is None for c in ("gt_x", "gt_y", "gt_heading", "loc_err_m", "ori_err_deg")), got
    assert math.isfinite(got["x"]) and got["n_inliers"] >= 0
    assert len(made) == 1 and not Path(made[0].name).exists(), "the temporary dataset must be removed"
    code, so, err = run_cli(capsys, "locate", "--pano", pair["pano"], "--tile", pair["tile"], "--mpp", 0.275,
                            "--heading-window", 5)
    assert code == 0, err
    assert "from the tile centre" in so and "lg NFA" in so and "meaningful" in so and "lat, lon" not in so
    assert f"{got['lg_nfa']:.2f}" in so


@pytest.mark.parametrize("args, words", [
    ([], ["--mpp", "corners"]),
    (["--mpp", 0.3, "--tile-center", "1,2", "--tile-corners", "1,2,0,3"], ["centre or its corners"]),
    (["--mpp", 0.3, "--tile-center", "1;2"], ["--tile-center", "2 comma-separated numbers"]),
    (["--mpp", 0.3, "--tile-center", "95,2"], ["latitude 95.0 out of range"]),
    (["--mpp", -1], ["must be > 0"]),
    (["--mpp", 0.3, "--camera", "1,2"], ["needs the tile's geography"]),
    (["--mpp", 0.3, "--heading-window", 200], ["[0, 180]"]),
])
def test_bad_settings_are_one_line_errors(capsys, pair, args, words):
    code, _, err = run_cli(capsys, "locate", "--pano", pair["pano"], "--tile", pair["tile"], *args)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)


def test_missing_file_is_named(tmp_path, capsys, pair):
    code, _, err = run_cli(capsys, "locate", "--pano", tmp_path / "nope.jpg", "--tile", pair["tile"], "--mpp", 0.3)
    assert code == 2 and "nope.jpg" in err and "panorama not found" in err, err


def _figure_texts(loc):
    """The legend entries and the title of the tile panel of ``show``'s figure of a locate run."""
    from slicecli.show import figure, open_scene, pair_rows

    meta = json.loads(loc.with_suffix(".meta.json").read_text())
    pr = pair_rows(loc, _loc(loc).iloc[0].query_id)
    ax = figure(open_scene(meta), pr).axes[-1]
    return [t.get_text() for t in ax.get_legend().get_texts()], ax.get_title()


def test_the_figure_quotes_errors_only_against_a_known_camera(tmp_path, capsys, pair):
    """Without --camera there is no truth: no 'truth' marker, no 'nan m' error in the legend, no
    heading error in the title (it would be measured against the prior); with it, all three."""
    base = ["locate", "--pano", pair["pano"], "--tile", pair["tile"], "--mpp", 0.275, "--estimator", "bev",
            "--heading-window", 5]
    code, _, err = run_cli(capsys, *base, "--out", tmp_path / "a")
    assert code == 0, err
    legend, title = _figure_texts(tmp_path / "a" / "locate-bev.csv")
    assert "truth" not in legend and not any("nan" in t for t in legend), legend
    assert "Slice-Loc" in legend and "heading error" not in title, title
    lat, lon = pair["centre"]
    code, _, err = run_cli(capsys, *base, "--tile-center", f"{lat!r},{lon!r}",
                           "--camera", "{!r},{!r}".format(*pair["camera"]), "--out", tmp_path / "b")
    assert code == 0, err
    legend, title = _figure_texts(tmp_path / "b" / "locate-bev.csv")
    assert "truth" in legend and any(t.startswith("Slice-Loc (") and t.endswith(" m)") for t in legend), legend
    assert "heading error" in title


def test_the_default_estimator_is_the_best_installed_one(tmp_path, capsys, pair, monkeypatch):
    """No --estimator: bev-net (the shipped best) where torch is installed, said in one line;
    without torch, bev, with the reason."""
    pytest.importorskip("torch")
    base = ["locate", "--pano", pair["pano"], "--tile", pair["tile"], "--mpp", 0.275, "--heading-window", 5]
    code, _, err = run_cli(capsys, *base, "--out", tmp_path / "a")
    assert code == 0, err
    assert "estimator bev-net: the best shipped estimator" in err and (tmp_path / "a" / "locate-bev-net.csv").is_file()
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "torch" else real(name, *a))
    code, _, err = run_cli(capsys, *base, "--out", tmp_path / "b")
    assert code == 0, err
    assert "estimator bev: bev-net needs torch" in err and (tmp_path / "b" / "locate-bev.csv").is_file()


def test_the_verdict_names_the_condition_that_held():
    from slicecli.commands.locate import verdict

    assert verdict(True, 0.0).endswith("(lg NFA < 0)") and "not" not in verdict(True, 0.0)
    assert verdict(False, 0.0).endswith("(lg NFA >= 0)") and "not meaningful" in verdict(False, 0.0)
    assert verdict(False, -1.5).endswith("(lg NFA >= -1.5)")
