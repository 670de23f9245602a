"""The VIGOR reader on a hand-made fake tree with real-format names and lines."""
import cv2
import numpy as np
import pandas as pd
import pytest

from slicecli.datasets.vigor import (camera_pixel_from_latlon, city_info, image_problem, parse_pano_name,
                                     parse_tile_name, read_satellite_list, read_split)
from slicecli.errors import SlicecliError

from _helpers import run_cli

PANO = "L-1poX8YZAmBZVLMqBu-4w,41.877949,-87.689396,.jpg"
T1 = "satellite_41.877971796211014_-87.68943505304125.png"
T2 = "satellite_41.877971796211014_-87.68899446364951.png"
T3 = "satellite_41.877651603627626_-87.68943505304125.png"  # half a tile (320 px) south of T1
T4 = "satellite_41.877651603627626_-87.68899446364951.png"
# SPEC 5.1's real Chicago line (first two groups), completed with the two tiles south of it.
LINE1 = f"{PANO} {T1} 23.0 -29.0 {T2} 20.0 300.0 {T3} -297.0 -29.0 {T4} -297.0 300.0"
PANO2 = "AAAAAAAAAAAAAAAAAAAAAA,41.877962,-87.689400,.jpg"
LINE2 = f"{PANO2} {T1} 9.8 -26.1 {T2} 9.8 301.77 {T3} -310.2 -26.1 {T4} -310.2 301.77"


def make_tree(root, lines, eol="\r\n", size=640):
    city = root / "Chicago"
    (city / "panorama").mkdir(parents=True)
    (city / "satellite").mkdir()
    (root / "splits" / "Chicago").mkdir(parents=True)
    tile = np.full((size, size, 3), 90, np.uint8)
    for t in (T1, T2, T3, T4):
        cv2.imwrite(str(city / "satellite" / t), tile)
    for p in (PANO, PANO2):
        cv2.imwrite(str(city / "panorama" / p), np.full((32, 64, 3), 120, np.uint8))
    text = eol.join(lines)  # no final newline, like the real files
    (root / "splits" / "Chicago" / "same_area_balanced_test.txt").write_bytes(text.encode())
    (root / "splits" / "Chicago" / "satellite_list.txt").write_bytes(eol.join([T1, T2, T3, T4]).encode())
    return root


@pytest.mark.parametrize("eol", ["\r\n", "\n"])
def test_reads_real_format(tmp_path, eol):
    root = make_tree(tmp_path, [LINE1, LINE2], eol)
    sp = read_split(root, "Chicago", "same_area_test")
    assert len(sp) == 2 and sp.tile_size == 640 and sp.meters_per_pixel == 0.111262
    assert not sp.info.synthetic and "SPEC" in sp.info.mpp_source
    q = sp.queries[0]
    assert (q.query_id, q.lat, q.lon) == ("L-1poX8YZAmBZVLMqBu-4w", 41.877949, -87.689396)
    assert q.pano_path == root / "Chicago" / "panorama" / PANO
    assert q.positive.name == T1 and q.positive.path == root / "Chicago" / "satellite" / T1
    assert (q.gt_x, q.gt_y) == (349.0, 343.0)  # row = 320 + d0, col = 320 - d1
    assert [t.name for t in q.semi_positives] == [T2, T3, T4]
    assert (q.semi_positives[0].x, q.semi_positives[0].y) == (20.0, 340.0)
    assert q.positive.lat == 41.877971796211014 and q.positive.lon == -87.68943505304125
    assert q.depth_path is None and q.heading_deg == 0.0 and q.line == 1
    x, y = camera_pixel_from_latlon(q, q.positive, sp.info)
    assert abs(x - 349) < 1 and abs(y - 343) < 1
    for t in sp.queries[1].tiles:  # the hand-made line is consistent everywhere
        x, y = camera_pixel_from_latlon(sp.queries[1], t, sp.info)
        assert abs(x - t.x) < 0.1 and abs(y - t.y) < 0.1
    assert sp.queries[1].line == 2 and (sp.queries[1].gt_x, sp.queries[1].gt_y) == (346.1, 329.8)
    assert read_satellite_list(root, "Chicago") == [T1, T2, T3, T4]


def test_resized_real_tiles_rescale_offsets(tmp_path):
    root = make_tree(tmp_path, [LINE1], size=320)
    sp = read_split(root, "Chicago", "same_area_test")
    assert sp.tile_size == 320 and sp.meters_per_pixel == pytest.approx(0.111262 * 2)
    assert (sp.queries[0].gt_x, sp.queries[0].gt_y) == (174.5, 171.5)
    assert (sp.queries[0].tiles[2].x, sp.queries[0].tiles[2].y) == (174.5, 11.5)


def test_name_parsers():
    assert parse_pano_name(PANO) == ("L-1poX8YZAmBZVLMqBu-4w", 41.877949, -87.689396)
    assert parse_tile_name(T2) == (41.877971796211014, -87.68899446364951)
    for bad in ("abc,1,2.jpg", "abc,x,2,.jpg", "abc,1,2,.png", ",1,2,.jpg", "a,95,2,.jpg"):
        with pytest.raises(SlicecliError):
            parse_pano_name(bad)
    for bad in ("satellite_1_2.jpg", "sat_1_2.png", "satellite_1_2_3.png", "satellite_a_2.png"):
        with pytest.raises(SlicecliError):
            parse_tile_name(bad)


@pytest.mark.parametrize("bad, msg", [
    (LINE2.rsplit(" ", 1)[0], "expected 13 whitespace-separated tokens, got 12"),
    (LINE2.replace(" 9.8 ", " abc ", 1), "offset d0 'abc' is not a number"),
    (LINE2.replace(",.jpg", ".jpg", 1), "is not '<panoid>,<lat>,<lon>,.jpg'"),
    (LINE2.replace(" -26.1 ", " -900.0 ", 1), "outside the 640 px tile"),
    (LINE2.replace(T1, "satellite_1_2_.png", 1), "is not 'satellite_<lat>_<lon>.png'"),
])
def test_malformed_line_names_file_and_line(tmp_path, bad, msg):
    root = make_tree(tmp_path, [LINE1, bad])
    split = root / "splits" / "Chicago" / "same_area_balanced_test.txt"
    with pytest.raises(SlicecliError) as ei:
        read_split(root, "Chicago", "same_area_test")
    assert str(ei.value).startswith(f"{split}, line 2: ") and msg in str(ei.value)
    sp = read_split(root, "Chicago", "same_area_test", skip_bad=True)
    assert len(sp) == 1 and sp.malformed_lines == 1 and sp.skipped[0][0] == 2


def test_missing_and_truncated_files(tmp_path):
    root = make_tree(tmp_path, [LINE1, LINE2])
    (root / "Chicago" / "panorama" / PANO2).unlink()
    with pytest.raises(SlicecliError, match=r"line 2: panorama .*AAAA.*: missing"):
        read_split(root, "Chicago", "same_area_test")
    sp = read_split(root, "Chicago", "same_area_test", skip_bad=True)
    assert len(sp) == 1 and sp.missing_panoramas == 1
    # A truncated tile breaks both lines.
    p = root / "Chicago" / "satellite" / T4
    p.write_bytes(p.read_bytes()[:200])
    assert image_problem(p) == "truncated PNG (no IEND chunk)"
    with pytest.raises(SlicecliError, match=r"line 1: tile .*: truncated PNG"):
        read_split(root, "Chicago", "same_area_test")
    sp = read_split(root, "Chicago", "same_area_test", skip_bad=True)
    assert len(sp) == 0 and sp.bad_images == 1 and sp.missing_panoramas == 1
    # Without the image check only existence counts.
    assert len(read_split(root, "Chicago", "same_area_test", check_images=False, skip_bad=True)) == 1
    j = root / "Chicago" / "panorama" / PANO
    j.write_bytes(j.read_bytes()[:-10])
    assert image_problem(j) == "truncated JPEG (no end-of-image marker)"


def test_unknown_city_and_missing_split(tmp_path):
    root = make_tree(tmp_path, [LINE1])
    (root / "Gotham").mkdir()
    with pytest.raises(SlicecliError, match="neither a real VIGOR city"):
        city_info(root, "Gotham")
    with pytest.raises(SlicecliError, match="no city directory"):
        city_info(root, "Nowhere")
    with pytest.raises(SlicecliError, match="split file not found"):
        read_split(root, "Chicago", "cross_area")


def test_inspect_cli(tmp_path, capsys):
    root = make_tree(tmp_path, [LINE1, LINE2])
    out = tmp_path / "gt.csv"
    code, so, se = run_cli(capsys, "inspect", "--root", root, "--city", "Chicago", "--split",
                           "same_area_test", "--out", out)
    assert code in (0, None), se
    df = pd.read_csv(out)
    assert list(df.columns) == ["query_id", "pano", "positive", "gt_x", "gt_y", "lat", "lon", "meters_per_pixel"]
    assert df.loc[0, "pano"] == PANO and df.loc[0, "positive"] == T1
    assert (df.loc[0, "gt_x"], df.loc[0, "gt_y"]) == (349.0, 343.0)
    assert "panoramas      2" in so and "640 px" in so and "0.111262" in so
    # A bad line: one-line error naming file and line, exit 2; --skip-bad counts it.
    (root / "Chicago" / "satellite" / T3).unlink()
    code, so, se = run_cli(capsys, "inspect", "--root", root, "--city", "Chicago", "--out", out)
    assert code == 2 and len(se.strip().splitlines()) == 1
    assert "same_area_balanced_test.txt, line 1: tile" in se and "missing" in se
    code, so, se = run_cli(capsys, "inspect", "--root", root, "--city", "Chicago", "--out", out, "--skip-bad")
    assert code in (0, None) and "tiles 2" in so and "skipped 2 bad lines" in so
    assert len(pd.read_csv(out)) == 0


def test_cross_area_cities(tmp_path):
    import json

    from slicecli.datasets.vigor import cross_area_cities

    root = make_tree(tmp_path, [LINE1])
    for name, role in (("SynthA", "train"), ("SynthB", "test")):
        (root / name).mkdir()
        (root / name / "meta.json").write_text(json.dumps({"meters_per_pixel": 0.11, "tile_size": 640,
                                                           "cross_area_role": role}))
    assert cross_area_cities(root) == {"train": ["SynthA"], "test": ["Chicago", "SynthB"]}


def test_a_querys_depth_map_is_decoded_once_and_reread_when_rewritten(tmp_path, monkeypatch):
    """cached_depth: the candidates of one query share one decode (it was decoded for each tile),
    the array equals load_depth's and is read-only (callers roll copies), and a rewritten file
    is decoded again (the key holds its size and modification time)."""
    import shutil
    from pathlib import Path

    import slicecli.datasets.vigor as vigor

    src = next((Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth" / "SynthB" / "depth").glob("*.png"))
    p = tmp_path / "d.png"
    shutil.copy(src, p)
    vigor._decoded_depth.cache_clear()
    calls = []
    real = vigor.load_depth
    monkeypatch.setattr(vigor, "load_depth", lambda *a: calls.append(a) or real(*a))
    a, b = vigor.cached_depth(p, 0.01), vigor.cached_depth(p, 0.01)
    assert len(calls) == 1 and a is b and np.array_equal(a, real(p, 0.01))
    with pytest.raises(ValueError):
        a[0, 0] = 1.0  # read-only: a caller writing into it would corrupt the next pair's truth
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    img[0, 0] = img[0, 0] + 1
    cv2.imwrite(str(p), img)
    import os

    os.utime(p, ns=(os.stat(p).st_atime_ns, os.stat(p).st_mtime_ns + 10**9))
    c = vigor.cached_depth(p, 0.01)
    assert len(calls) == 2 and c[0, 0] != a[0, 0]
