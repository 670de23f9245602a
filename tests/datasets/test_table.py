"""The table layout (queries.csv + tiles.csv): positives as VIGOR defines them, splits, errors
that name the file, line and column, `dataset check`, and `dataset convert` round trips that
give the same outputs as the VIGOR tree they came from."""

import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from _helpers import run_cli

from slicecli.datasets import detect_layout, read_split, tile_centres, tile_ids
from slicecli.datasets.table import LAYOUT
from slicecli.errors import SlicecliError
from slicecli.geo import latlon_to_tile_pixel, local_to_latlon

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"
S, MPP, LAT0, LON0 = 32, 0.5, 40.0, -75.0  # tile px, m/px, grid origin
HALF_M = S * MPP / 2  # 8 m: tiles are spaced half a tile (8 m) apart, as VIGOR's


def grid_latlon(i, j):
    """Centre of tile (row i, column j) of a 3 x 3 grid, spaced half a tile, row 0 northmost."""
    lat, lon = local_to_latlon(j * HALF_M, -i * HALF_M, LAT0, LON0)
    return float(lat), float(lon)


def make_table(folder, queries, *, tiles=None, header="id,pano,lat,lon,split", pano_shape=(16, 32)):
    """A table folder: the 3 x 3 grid of random tiles ``t<i><j>`` (or ``tiles`` rows) and one
    random panorama per query row (``(id, lat, lon, split)``)."""
    rng = np.random.default_rng(0)
    (folder / "img").mkdir(parents=True)
    rows = ["id,image,lat,lon,meters_per_pixel"]
    for i in range(3):
        for j in range(3):
            cv2.imwrite(str(folder / "img" / f"t{i}{j}.png"), rng.integers(0, 255, (S, S, 3), np.uint8))
            lat, lon = grid_latlon(i, j)
            rows.append(f"t{i}{j},img/t{i}{j}.png,{lat!r},{lon!r},{MPP}")
    (folder / "tiles.csv").write_text("\n".join(tiles or rows) + "\n")
    qrows = [header]
    for q in queries:
        cv2.imwrite(str(folder / "img" / f"{q[0]}.jpg"), rng.integers(0, 255, (*pano_shape, 3), np.uint8))
        qrows.append(",".join([q[0], f"img/{q[0]}.jpg"] + [repr(v) if isinstance(v, float) else str(v) for v in q[1:]]))
    (folder / "queries.csv").write_text("\n".join(qrows) + "\n")
    return folder


def offset(i, j, de, dn):
    """lat/lon ``de`` m east and ``dn`` m north of the centre of tile (i, j)."""
    lat, lon = local_to_latlon(j * HALF_M + de, -i * HALF_M + dn, LAT0, LON0)
    return float(lat), float(lon)


def test_positive_is_the_nearest_containing_tile_and_the_pixel_is_closed_form(tmp_path):
    # a camera 2 m east, 3 m south of tile (1, 1)'s centre lies in its central quarter (+-4 m),
    # and in the three tiles around it towards the south-east: (1, 2), (2, 1), (2, 2)
    lat, lon = offset(1, 1, 2.0, -3.0)
    make_table(tmp_path / "city", [("q0", lat, lon, "test"), ("q1", *offset(0, 0, -1.0, 1.0), "train")])
    assert detect_layout(tmp_path) == "table"
    sp = read_split(tmp_path, "city", "same_area_test")  # the VIGOR name matches split "test"
    assert [q.query_id for q in sp.queries] == ["q0"], "split filtering is wrong"
    q = sp.queries[0]
    assert q.positive.name == "t11", "the positive must be the tile whose centre is nearest"
    # semi-positives: the other containing tiles, nearest first (distances 5, ~5.8, ~7.8 m)
    assert [t.name for t in q.semi_positives] == ["t21", "t12", "t22"]
    x, y = latlon_to_tile_pixel(lat, lon, *grid_latlon(1, 1), MPP, S)
    assert (q.gt_x, q.gt_y) == (float(x), float(y))
    # closed form: 2 m east, 3 m south at 0.5 m/px -> (16 + 4, 16 + 6); the grid was laid out in
    # the projection around (LAT0, LON0), the tile's pixel uses the one around its own centre
    # 8 m further south: cos(lat) differs by ~1e-6 relative, ~1e-5 px over the 16 m offset
    assert q.gt_x == pytest.approx(20.0, abs=1e-4) and q.gt_y == pytest.approx(22.0, abs=1e-4)
    assert q.meters_per_pixel == MPP and sp.info.tile_size == S and sp.info.layout == "table"
    # another tile's camera pixel comes from the lat/lon through that tile's own centre
    gx, gy = LAYOUT.camera_pixel(sp.info, q, "t00", None)
    assert (gx, gy) == pytest.approx((20.0 + 16, 22.0 + 16), abs=1e-4)
    # pixel -> lat/lon is the inverse (the estimate's lat/lon in LOC.csv)
    la, lo = LAYOUT.pixel_latlon(sp.info, "t11", q.gt_x, q.gt_y)
    assert la == pytest.approx(lat, abs=1e-12) and lo == pytest.approx(lon, abs=1e-12)
    # every row with "all"; a .csv name is a queries table of its own
    assert len(read_split(tmp_path, "city", "all")) == 2
    q1 = (tmp_path / "city" / "queries.csv").read_text().splitlines()[2]
    (tmp_path / "city" / "val.csv").write_text("id,pano,lat,lon,split\n" + q1 + "\n")
    assert [q.query_id for q in read_split(tmp_path, "city", "val.csv").queries] == ["q1"]
    ids, paths, tlat, _ = tile_ids(tmp_path, "city")
    assert ids[0] == "t00" and paths[0] == tmp_path / "city" / "img" / "t00.png" and tlat[0] == grid_latlon(0, 0)[0]


def test_corner_tiles_explicit_tile_and_pixel(tmp_path):
    lat, lon = grid_latlon(0, 0)
    tl = [float(v) for v in local_to_latlon(-HALF_M, HALF_M, lat, lon)]
    br = [float(v) for v in local_to_latlon(HALF_M, -HALF_M, lat, lon)]
    tiles = ["id,image,tl_lat,tl_lon,br_lat,br_lon", f"t00,img/t00.png,{tl[0]!r},{tl[1]!r},{br[0]!r},{br[1]!r}"]
    make_table(tmp_path / "c", [("q0", lat, lon, "t00", 3.5, 4.5)], tiles=tiles, header="id,pano,lat,lon,tile,x,y")
    q = read_split(tmp_path, "c").queries[0]
    # the corners give the centre (their midpoint) and 16 m / 32 px = 0.5 m/px
    assert q.meters_per_pixel == pytest.approx(MPP, rel=1e-9)
    assert q.positive.lat == pytest.approx(lat, abs=1e-12) and q.positive.lon == pytest.approx(lon, abs=1e-12)
    assert (q.gt_x, q.gt_y) == (3.5, 4.5), "an explicit camera pixel must win over the lat/lon"


@pytest.mark.parametrize("edit, words", [
    (lambda q, t: q.replace("q0,img/q0.jpg,40.0", "q0,img/q0.jpg,91.0"), ["queries.csv", "line 2", "column lat", "out of range"]),
    (lambda q, t: q.replace("id,pano", "id,panorama"), ["queries.csv", "unknown column 'panorama'"]),
    (lambda q, t: q + "q0,img/q0.jpg,40.0,-75.0,test\n", ["queries.csv", "line 4", "column id", "twice"]),
    (lambda q, t: q.replace("img/q1.jpg", "img/nope.jpg"), ["line 3", "column pano", "nope.jpg", "not found"]),
    (lambda q, t: q.replace("q1,img/q1.jpg,40.0,-75.0", "q1,img/q1.jpg,41.0,-75.0"),
     ["line 3", "column lat", "no tile", "contains the camera", "m away"]),
    (lambda q, t: (q, t.replace(",0.5\n", ",abc\n", 1)), ["tiles.csv", "line 2", "column meters_per_pixel", "'abc'"]),
])
def test_bad_rows_name_the_file_line_and_column(tmp_path, capsys, edit, words):
    folder = make_table(tmp_path / "city", [("q0", 40.0, -75.0, "test"), ("q1", 40.0, -75.0, "test")])
    q, t = (folder / "queries.csv").read_text(), (folder / "tiles.csv").read_text()
    res = edit(q, t)
    q, t = res if isinstance(res, tuple) else (res, t)
    (folder / "queries.csv").write_text(q)
    (folder / "tiles.csv").write_text(t)
    code, _, err = run_cli(capsys, "inspect", "--root", tmp_path, "--city", "city", "--split", "all")
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err, (w, err)
    # `dataset check` reports the same problem, one line each, and exits non-zero
    code, out, err = run_cli(capsys, "dataset", "check", folder)
    assert code == 1, (out, err)
    assert any(all(w in line for w in words[1:]) for line in out.splitlines()), out


def test_skip_bad_counts_and_check_lists_every_problem(tmp_path, capsys):
    folder = make_table(tmp_path / "city", [("q0", 40.0, -75.0, "test"), ("q1", 40.0, -75.0, "test"),
                                            ("q2", 50.0, -75.0, "test")], pano_shape=(16, 32))
    (folder / "img" / "q1.jpg").unlink()
    sp = read_split(tmp_path, "city", "all", skip_bad=True)
    assert [q.query_id for q in sp.queries] == ["q0"]
    assert sp.missing_panoramas == 1 and sp.malformed_lines == 1 and len(sp.skipped) == 2
    cv2.imwrite(str(folder / "img" / "t22.png"), np.zeros((S, S + 1, 3), np.uint8))  # not square
    cv2.imwrite(str(folder / "img" / "q0.jpg"), np.zeros((16, 16, 3), np.uint8))  # not 2:1
    code, out, err = run_cli(capsys, "dataset", "check", folder)
    lines = out.strip().splitlines()
    assert code == 1 and "4 problems found" in err, (out, err)
    assert len(lines) == 4, out
    assert "t22.png" in lines[0] and "not square" in lines[0]
    assert "line 2" in lines[1] and "not 2:1" in lines[1]
    assert "line 3" in lines[2] and "q1.jpg" in lines[2]
    assert "line 4" in lines[3] and "no tile" in lines[3]


def test_check_passes_a_good_table(tmp_path, capsys):
    folder = make_table(tmp_path / "city", [("q0", *offset(1, 1, 0.0, 0.0), "test")])
    code, out, err = run_cli(capsys, "dataset", "check", tmp_path)  # a root holding table folders
    assert code == 0 and out == "" and "0 problems" in err, (out, err)
    assert LAYOUT.tile_path(read_split(tmp_path, "city").info, "t01") == folder / "img" / "t01.png"


def _outputs(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())
            if p.suffix == ".csv" and not p.name.startswith("gt")}


def _chain(tmp_path, capsys, *, full):
    """retrieve -> localize (top 2) -> inspect [-> make-pairs -> localize] -> report on a copy
    of the sample city (its first two test queries) and on its tables: every CSV the same bytes
    (the tables keep ids, paths, the split offsets' pixel, m/px, camera height and depth unit).
    Without ``full`` only the tiles of those queries and a few more are listed (quick)."""
    root = tmp_path / "vigor"
    shutil.copytree(SAMPLE / "SynthB", root / "SynthB", ignore=shutil.ignore_patterns("poses.csv"))
    shutil.copytree(SAMPLE / "splits" / "SynthB", root / "splits" / "SynthB")
    split = root / "splits" / "SynthB" / "same_area_balanced_test.txt"
    lines = split.read_text().splitlines()[:2]
    split.write_text("\n".join(lines) + "\n")
    if not full:  # every split file holds the two queries (convert reads them all), few tiles listed
        for f in ("same_area_balanced_train.txt", "pano_label_balanced.txt"):
            (root / "splits" / "SynthB" / f).write_text("\n".join(lines) + "\n")
        lst = root / "splits" / "SynthB" / "satellite_list.txt"
        used = {tok for line in lines for tok in line.split() if tok.startswith("satellite_")}
        names = lst.read_text().split()
        lst.write_text("\n".join([n for n in names if n in used] + [n for n in names if n not in used][:4]) + "\n")
    tables = tmp_path / "tables"
    code, _, err = run_cli(capsys, "dataset", "convert", "--from", "vigor", root, "--out", tables)
    assert code == 0, err
    assert run_cli(capsys, "dataset", "check", tables / "SynthB", "--headers-only")[0] == 0
    q = (tables / "SynthB" / "queries.csv").read_text()
    assert str(tmp_path) not in q and ",\"../../vigor/SynthB/panorama/" in q, "paths must be relative"
    outs = {}
    for name, r in (("vigor", root), ("table", tables)):
        d = tmp_path / f"out-{name}"
        d.mkdir()
        common = ["--root", r, "--city", "SynthB"]
        steps = [["retrieve", *common, "--encoder", "polar", "--topk", "2", "--gps-noise-m", "200",
                  "--no-progress", "--out", d / "RET.csv"],
                 ["localize", *common, "--retrieval", d / "RET.csv", "--estimator", "oracle", "--no-progress",
                  *([] if full else ["--topk", "1"]), "--out", d / "LOC.csv"],
                 ["inspect", *common, "--out", d / "gt.csv"]]
        if full:
            steps += [["make-pairs", *common, "--mode", "random", "--seed", "1", "--out", d / "pairs.csv"],
                      ["localize", *common, "--pairs", d / "pairs.csv", "--estimator", "oracle", "--no-progress",
                       "--out", d / "LOCR.csv"]]
        if full or name == "table":  # quick: the report on the tables only (its one layout call below)
            # the +quarter rows need VIGOR's grid (a table's positive is the nearest centre): compared
            # without them, and the table's report says why it has none
            steps.append(["report", "--retrieval", d / "RET.csv", "--loc", d / "LOC.csv", "--gt", d / "gt.csv",
                          *(["--random-loc", d / "LOCR.csv"] if full else []), "--out", d / "rep",
                          *(["--no-quarter"] if name == "vigor" else [])])
        for s in steps:
            code, _, e = run_cli(capsys, *s)
            assert code == 0, (name, s[0], e)
        outs[name] = {**_outputs(d), **({"rep/" + k: v for k, v in _outputs(d / "rep").items()}
                                         if (d / "rep").exists() else {})}
        if name == "table":
            assert "+quarter rows omitted: the table layout defines no positive square." in (
                d / "rep" / "report.md").read_text()
    if not full:
        # the report's one layout-dependent input: the retrieved tiles' centres, bit for bit
        ids = pd.read_csv(tmp_path / "out-vigor" / "RET.csv")["ref_id"]
        for a, b in zip(tile_centres(ids, "vigor"), tile_centres(ids, "table", root=tables, city="SynthB")):
            np.testing.assert_array_equal(a, b)
        v = pd.read_csv(tmp_path / "out-table" / "rep" / "validation.csv")
        # every row that validates references covers both queries (the oracle rows have no confusion counts)
        conf_rows = v[~v["method"].str.startswith("oracle")]
        assert v["method"].iloc[0] == "Retrieval" and (conf_rows[["TP", "FP", "TN", "FN"]].sum(axis=1) == 2).all()
        assert len(conf_rows) == len(v) - 2, "the two oracle rows (oracle@K, oracle-loc@K)"
        outs["table"] = {k: b for k, b in outs["table"].items() if not k.startswith("rep/")}
    assert set(outs["vigor"]) == set(outs["table"]) and {"RET.csv", "LOC.csv", "LOC.poses.csv"} <= set(outs["vigor"])
    for k in outs["vigor"]:
        assert outs["vigor"][k] == outs["table"][k], f"{k} differs between the VIGOR tree and its tables"
    # the truth files agree too, but name the panorama as each layout does (a file name / a path)
    gv, gtab = (pd.read_csv(tmp_path / f"out-{n}" / "gt.csv") for n in ("vigor", "table"))
    pd.testing.assert_frame_equal(gv.drop(columns="pano"), gtab.drop(columns="pano"))


def test_converted_vigor_city_retrieves_localizes_and_reports_the_same(tmp_path, capsys):
    _chain(tmp_path, capsys, full=False)


@pytest.mark.slow
def test_converted_vigor_city_gives_the_same_chain_outputs_on_every_tile(tmp_path, capsys):
    """Every tile of the city listed, and the random-reference study (make-pairs) too."""
    _chain(tmp_path, capsys, full=True)


def test_unknown_table_folder_and_empty_split(tmp_path):
    make_table(tmp_path / "city", [("q0", *offset(1, 1, 0.0, 0.0), "train")])
    with pytest.raises(SlicecliError, match="no query of split 'same_area_test'.*holds: train"):
        read_split(tmp_path, "city", "same_area_test")
    with pytest.raises(SlicecliError, match="no table folder 'other'"):
        read_split(tmp_path, "other", "all", layout="table")
    assert math.isfinite(read_split(tmp_path, "city", "same_area_train").queries[0].lat)


@pytest.mark.slow
def test_converted_dress_city_keeps_the_raw_tiles(tmp_path, capsys):
    """DReSS-D -> tables: the same queries at their own raw tile's centre (the evaluation shift
    and o_rand are the layout's protocol, not carried), the tiles' UTM m/px, and the camera's
    lat/lon lands on that centre through the tables' corners within 0.5 px (UTM's scale factor
    against the local projection, as between the two layouts of one world)."""
    from slicecli import synth
    from slicecli.synth.config import make_config

    conf = make_config("sample", "medium", {"world_size_m": 200.0, "panos_per_city": 2, "pano_width": 256,
                                            "pano_height": 128, "seed": 5, "cities": ["D"]})
    synth.main(conf, tmp_path / "dress", progress=False, layout="dress-d")
    code, _, err = run_cli(capsys, "dataset", "convert", "--from", "dress-d", tmp_path / "dress", "--out", tmp_path / "t")
    assert code == 0, err
    assert run_cli(capsys, "dataset", "check", tmp_path / "t")[0] == 0
    sd = read_split(tmp_path / "dress", "D", "cross_area")
    st = read_split(tmp_path / "t", "D", "cross_area")
    assert [q.query_id for q in st.queries] == [q.query_id for q in sd.queries]
    S = st.tile_size
    for qd, qt in zip(sd.queries, st.queries):
        assert (qt.lat, qt.lon, qt.positive.name) == (qd.lat, qd.lon, qd.positive.name)
        assert (qt.gt_x, qt.gt_y) == (S / 2, S / 2) and qt.tile_shift == (0.0, 0.0) and qt.o_rand is None
        assert qt.meters_per_pixel == qd.meters_per_pixel
        x, y = latlon_to_tile_pixel(qt.lat, qt.lon, qt.positive.lat, qt.positive.lon, qt.meters_per_pixel, S)
        assert abs(x - S / 2) < 0.5 and abs(y - S / 2) < 0.5, (x, y)
    code, _, err = run_cli(capsys, "localize", "--root", tmp_path / "t", "--city", "D", "--split", "all",
                           "--estimator", "oracle", "--limit", 1, "--out", tmp_path / "loc.csv", "--no-progress")
    assert code == 0, err


def test_a_pair_with_another_tile_takes_that_tiles_scale(tmp_path):
    """Tiles of one table may differ in m/px: a pair with a tile other than the query's positive
    is localized at that tile's own scale, its camera pixel through that tile's geometry."""
    from slicecli.localize import Pair
    from slicecli.localize.worker import make_task

    lat, lon = grid_latlon(0, 0)
    rows = ["id,image,lat,lon,meters_per_pixel"] + [
        f"t{i}{j},img/t{i}{j}.png,{grid_latlon(i, j)[0]!r},{grid_latlon(i, j)[1]!r},{MPP if (i, j) != (2, 2) else 0.25}"
        for i in range(3) for j in range(3)]
    make_table(tmp_path / "city", [("q0", *offset(1, 1, 1.0, -1.0), "test")], tiles=rows)
    sp = read_split(tmp_path, "city")
    q = sp.queries[0]
    assert q.positive.name == "t11" and q.meters_per_pixel == MPP
    far = make_task(Pair(q, "t22", LAYOUT.tile_path(sp.info, "t22")), sp.info, 2.5)
    assert far["mpp"] == 0.25, "the pair must use tile t22's own m/px"
    # 1 m east, 1 m south of t11's centre = 7 m west, 7 m north of t22's: 16 -/+ 7 / 0.25 px
    assert (far["gt_x"], far["gt_y"]) == pytest.approx((16 - 28, 16 - 28), abs=1e-3)
    assert make_task(Pair(q, "t11", q.positive.path), sp.info, 2.5)["mpp"] == MPP
