"""slicecli slice: both presets written losslessly, slices.json, depth offsets, bad input."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from _helpers import run_cli
from slicecli import slicing

CITY = Path(__file__).resolve().parents[1] / "sample_data" / "vigor_synth" / "SynthA"


@pytest.fixture(scope="module")
def pano_and_depth():
    pano = sorted((CITY / "panorama").glob("*.jpg"))[0]
    return pano, CITY / "depth" / (pano.name.split(",")[0] + ".png")


@pytest.mark.parametrize("preset", ["slice-loc", "default"])
def test_both_presets_write_what_make_slices_makes(tmp_path, capsys, pano_and_depth, preset):
    pano, depth = pano_and_depth
    out = tmp_path / "s"
    code, _, err = run_cli(capsys, "slice", "--pano", pano, "--preset", preset, "--slices", 6, "--size", 64,
                           "--depth", depth, "--out", out)
    assert code == 0, err
    doc = json.loads((out / "slices.json").read_text())
    conf = slicing.SliceConf(n=6, size=64, convention="slice-loc" if preset == "slice-loc" else "project")
    expect = slicing.make_slices(cv2.imread(str(pano)), conf)
    for i in range(6):
        np.testing.assert_array_equal(cv2.imread(str(out / f"{i}.png")), expect[i])  # lossless
    assert sorted(p.name for p in out.iterdir()) == sorted([f"{i}.png" for i in range(6)] + ["slices.json"])
    az = [s["azimuth_deg"] for s in doc["slices"]]
    np.testing.assert_allclose(az, slicing.slice_azimuths(6, 0.0, conf.convention))
    assert doc["convention"] == conf.convention and doc["n"] == 6
    from slicecli.datasets.vigor import load_depth

    offs, count = slicing.scene_offsets(load_depth(depth), conf)
    for s, o, c in zip(doc["slices"], offs, count):
        assert s["depth_px"] == c and s["scene_offset_m"] == ([float(o[0]), float(o[1])] if c else None)
        assert s["pitch_deg"] == 30.0 and s["hfov_deg"] == 90.0 and s["size_px"] == 64


def test_rotation_rerun_and_bad_input(tmp_path, capsys, pano_and_depth):
    pano, _ = pano_and_depth
    out = tmp_path / "s"
    assert run_cli(capsys, "slice", "--pano", pano, "--slices", 6, "--size", 32, "--out", out)[0] == 0
    # a rerun with fewer slices and a rotation replaces the folder: no stale 4.png, 5.png
    code, _, err = run_cli(capsys, "slice", "--pano", pano, "--slices", 4, "--size", 32, "--rotation", 10, "--out", out)
    assert code == 0, err
    assert sorted(p.name for p in out.iterdir()) == ["0.png", "1.png", "2.png", "3.png", "slices.json"]
    doc = json.loads((out / "slices.json").read_text())
    assert doc["slices"][1]["azimuth_deg"] == pytest.approx(180.0 + 10.0 + 90.0)
    before = (out / "slices.json").read_text()
    for args, fragment in ((["--pano", tmp_path / "none.jpg"], "panorama not found"),
                           (["--pano", pano, "--preset", "default", "--rotation", 5], "rotation"),
                           (["--pano", pano, "--depth", tmp_path / "none.png"], "depth map not found")):
        code, _, err = run_cli(capsys, "slice", *args, "--out", out)
        assert code != 0 and fragment in err and len(err.strip().splitlines()) == 1
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not an image")
    code, _, err = run_cli(capsys, "slice", "--pano", bad, "--out", out)
    assert code != 0 and "bad.jpg" in err and "not a PNG or JPEG" in err
    assert (out / "slices.json").read_text() == before  # nothing already written was lost
