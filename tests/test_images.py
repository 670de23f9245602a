"""Every image reader names the file and the problem: decompression bombs, truncated files,
wrong bit depths, garbage; --skip-bad skips such a pair alone."""

import shutil
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from _helpers import run_cli
from slicecli.errors import SlicecliError
from slicecli.images import max_pixels, read_image

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "vigor_synth"


def bomb_png(path, w=60000, h=60000):
    """A valid, tiny PNG whose header claims w x h px."""
    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))
    return path


def test_reader_cases(tmp_path):
    with pytest.raises(SlicecliError, match=rf"b.png: tile header says 60000 x 60000 px, over the {max_pixels()} px"):
        read_image(bomb_png(tmp_path / "b.png"), "tile")
    ok = tmp_path / "ok.jpg"
    cv2.imwrite(str(ok), np.full((16, 32, 3), 90, np.uint8))
    assert read_image(ok, "panorama").shape == (16, 32, 3)
    cut = tmp_path / "cut.jpg"
    cut.write_bytes(ok.read_bytes()[:-40])
    with pytest.raises(SlicecliError, match="cut.jpg: panorama: truncated JPEG"):
        read_image(cut, "panorama")
    g16 = tmp_path / "g16.png"
    cv2.imwrite(str(g16), np.full((8, 16), 1000, np.uint16))
    with pytest.raises(SlicecliError, match="g16.png: panorama has 'I;16' pixels; panoramas and tiles must be 8-bit"):
        read_image(g16, "panorama")
    assert read_image(g16, "depth map", depth=True).dtype == np.uint16
    g8 = tmp_path / "g8.png"
    cv2.imwrite(str(g8), np.full((8, 16), 10, np.uint8))
    with pytest.raises(SlicecliError, match="g8.png: depth map is 'L', not a single-channel 16-bit PNG"):
        read_image(g8, "depth map", depth=True)
    assert read_image(g8, "tile").shape == (8, 16, 3)  # grey 8-bit: read as colour
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 40 + b"IEND\xaeB`\x82")
    with pytest.raises(SlicecliError, match="junk.png: cannot read the image header"):
        read_image(junk, "tile")
    with pytest.raises(SlicecliError, match="none.png: tile not found"):
        read_image(tmp_path / "none.png", "tile")


def test_depth_npy_garbage(tmp_path):
    from slicecli.datasets.vigor import load_depth

    bad = tmp_path / "d.npy"
    bad.write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(SlicecliError, match="d.npy: not a readable depth map"):
        load_depth(bad)
    np.save(bad, np.zeros((2, 3, 4)))
    with pytest.raises(SlicecliError, match="2-D numeric array"):
        load_depth(bad)


def test_a_bomb_panorama_stops_localize_naming_it_and_skip_bad_skips_it(tmp_path, capsys):
    root = tmp_path / "data"
    shutil.copytree(SAMPLE / "SynthB", root / "SynthB")
    shutil.copytree(SAMPLE / "splits" / "SynthB", root / "splits" / "SynthB")
    first = (root / "splits" / "SynthB" / "same_area_balanced_test.txt").read_text().split()[0]
    pano = root / "SynthB" / "panorama" / first
    qid = pano.name.split(",")[0]
    pano.unlink()
    bomb_png(pano)  # a PNG behind a .jpg name, as a hostile file would be
    args = ["localize", "--root", root, "--city", "SynthB", "--estimator", "oracle", "--no-progress"]
    out = tmp_path / "LOC.csv"
    code, _, err = run_cli(capsys, *args, "--out", out)
    lines = err.strip().splitlines()
    assert code != 0 and len(lines) == 1 and pano.name in lines[0] and "60000 x 60000" in lines[0]
    assert "internal error" not in err and not out.exists()
    code, _, err = run_cli(capsys, *args, "--skip-bad", "--out", out)
    assert code == 0 and "1 skipped" in err
    import pandas as pd

    assert qid not in set(pd.read_csv(out, dtype={"query_id": str}).query_id)
