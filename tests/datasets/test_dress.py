"""DReSS-D: the reader, one synthetic world written in both layouts read alike, geography
(UTM zones), the whole chain on the layout, export-poses, and every bad input named."""

import shutil

import numpy as np
import pandas as pd
import pytest

from _helpers import run_cli
from slicecli import synth
from slicecli.datasets import detect_layout, read_split
from slicecli.datasets import dress
from slicecli.errors import SlicecliError
from slicecli.synth.config import make_config

TINY = {"world_size_m": 200.0, "panos_per_city": 4, "pano_width": 256, "pano_height": 128, "seed": 5}


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    """The same synthetic world in the VIGOR and the DReSS-D layout."""
    conf = make_config("sample", "medium", TINY)
    base = tmp_path_factory.mktemp("layouts")
    synth.main(conf, base / "vigor", progress=False)
    synth.main(conf, base / "dress", progress=False, layout="dress-d")
    return conf, base / "vigor", base / "dress"


def test_layout_detection(worlds):
    _, v, d = worlds
    assert detect_layout(v) == "vigor" and detect_layout(d) == "dress-d"
    assert detect_layout(v, "dress-d") == "dress-d"
    with pytest.raises(SlicecliError, match="unknown dataset layout"):
        detect_layout(v, "kitti")


def test_both_layouts_of_one_world_agree(worlds):
    """Cameras: the DReSS-D truth is the tile centre + the 160-px shift, and the panorama's
    lat/lon lands on the tile centre through tl_pos.txt + UTM within 0.5 px (UTM's scale factor
    ~0.9996 against the generator's local metres is 0.05 px over a half tile); the per-tile m/px
    is the generator's within that scale factor. Scene points: the 8-bit quarter-size depth
    gives the same per-slice ground offsets as the 16-bit one within its quantisation (0.1 m of
    rounding, plus the quarter-size sampling of depth edges)."""
    from slicecli.datasets import load_depth
    from slicecli.slicing import SliceConf, scene_offsets

    conf, v, d = worlds
    for city in conf.cities:
        sv = read_split(v, city, "cross_area")
        sd = read_split(d, city, "cross_area")
        assert sd.info.layout == "dress-d" and sd.tile_size == conf.tile_size_px
        by_id = {q.query_id: q for q in sv.queries}
        assert {q.query_id for q in sd.queries} == set(by_id)
        S = sd.tile_size
        for q in sd.queries:
            qv = by_id[q.query_id]
            assert (q.lat, q.lon) == (qv.lat, qv.lon)
            assert (q.gt_x, q.gt_y) == (S / 2 + q.tile_shift[0], S / 2 + q.tile_shift[1])
            geo = dress.TileGeo.from_file(q.positive.path.parent / "tl_pos.txt", S)
            px, py = geo.to_pixel(q.lon, q.lat)
            assert abs(px - S / 2) < 0.5 and abs(py - S / 2) < 0.5
            assert q.meters_per_pixel == pytest.approx(conf.meters_per_pixel, rel=1e-3)
            assert abs(q.tile_shift[0]) <= 160 * min(1, S / 4 / 160) and -1 <= q.o_rand <= 1
            pano_shape = (conf.pano_height, conf.pano_width)
            sc = SliceConf(n=12, size=64)
            a, na = scene_offsets(load_depth(qv.depth_path, 0.01), sc)
            b, nb = scene_offsets(load_depth(q.depth_path, shape=pano_shape), sc)
            ok = (na > 200) & (nb > 200)
            assert ok.sum() >= 6
            assert np.abs(a[ok] - b[ok]).max() < 0.6


def test_utm_zones_and_geography(tmp_path):
    assert dress.utm_epsg(-75.0, 40.0) == 32618
    assert dress.utm_epsg(151.2, -33.9) == 32756  # Sydney: south
    assert dress.utm_epsg(-72.0, 10.0) == 32619  # a zone edge belongs to the zone east of it
    assert dress.utm_epsg(-72.0000001, 10.0) == 32618
    assert dress.utm_epsg(-180.0, 0.0) == 32601 and dress.utm_epsg(180.0, -1.0) == 32760
    # a 640-px Sydney tile of ~0.1 m/px: south of the equator the latitude step is negative
    p = tmp_path / "tl_pos.txt"
    p.write_text("151.2 -33.9\n151.2006 -33.900541\n")
    g = dress.TileGeo.from_file(p, 640)
    assert g.epsg == 32756 and g.sol_lat < 0
    assert 0.09 < g.meters_per_pixel < 0.11
    x, y = g.to_pixel(*g.to_lonlat(12.0, 600.0))
    # a round trip through degrees: float64 spacing at 151 deg (2.8e-14) over ~1e-6 deg per px
    tol = 4 * np.spacing(151.2) / min(abs(g.sol_lon), abs(g.sol_lat))
    assert (float(x), float(y)) == pytest.approx((12.0, 600.0), abs=tol)


def test_the_chain_on_dress_d(worlds, tmp_path, capsys):
    """inspect, localize with bev (the public protocol: shifted tile, o_rand * noise), random
    pairs, export-poses / import-poses identity, and a recipe run with a report."""
    conf, _, d = worlds
    city = conf.cities[0]
    code, out, err = run_cli(capsys, "inspect", "--root", d, "--city", city, "--split", "cross_area",
                             "--out", tmp_path / "gt.csv")
    assert code == 0, err
    assert "tl_pos.txt (UTM, per tile" in out
    gt = pd.read_csv(tmp_path / "gt.csv", dtype={"query_id": str})
    assert len(gt) == 4 and gt.positive.str.endswith("/satellite.jpg").all()
    assert (gt.meters_per_pixel.to_numpy() == [q.meters_per_pixel for q in read_split(d, city, "cross_area").queries]).all()
    loc = tmp_path / "LOC.csv"
    code, _, err = run_cli(capsys, "localize", "--root", d, "--city", city, "--split", "cross_area",
                           "--estimator", "bev", "--no-progress", "--out", loc)
    assert code == 0, err
    df = pd.read_csv(loc, dtype={"query_id": str})
    sp = read_split(d, city, "cross_area")
    o = {q.query_id: q.o_rand for q in sp.queries}
    for _, r in df.iterrows():  # the heading truth follows o_rand * rotation_noise (45)
        k = round(o[r.query_id] * 45 / 360 * conf.pano_width)
        assert r.gt_heading == pytest.approx((360 * k / conf.pano_width) % 360, abs=1e-9)
    assert (df.loc_err_m < 10).sum() >= 2  # bev on 4 small-world queries (measured: 3 within 2.4 m)
    poses = pd.read_csv(tmp_path / "LOC.poses.csv")
    assert poses.scene_x.notna().all()  # scene truth from the 8-bit depth
    # the csv estimator on DReSS-D: bev's poses handed back give bev's localization, row for row
    code, _, err = run_cli(capsys, "localize", "--root", d, "--city", city, "--split", "cross_area", "--estimator", "csv",
                           "--estimator-set", f"path={tmp_path / 'LOC.poses.csv'}", "--no-progress",
                           "--out", tmp_path / "csv" / "LOC.csv")
    assert code == 0, err
    again = pd.read_csv(tmp_path / "csv" / "LOC.csv", dtype={"query_id": str})
    cols = ["query_id", "ref_id", "x", "y", "heading", "lg_nfa", "loc_err_m", "gt_heading"]
    pd.testing.assert_frame_equal(again[cols], df[cols])
    exp = tmp_path / "Pose3DoF"
    S = sp.tile_size
    assert run_cli(capsys, "export-poses", "--poses", tmp_path / "LOC.poses.csv", "--tile-size", S, "--out", exp)[0] == 0
    assert sorted(p.stem for p in exp.glob("*.npy")) == sorted(df.query_id)
    assert run_cli(capsys, "import-poses", exp, "--tile-size", S, "--out", tmp_path / "back.csv")[0] == 0
    back = pd.read_csv(tmp_path / "back.csv", dtype={"query_id": str}).merge(
        poses.astype({"query_id": str}), on=["query_id", "slice"])
    assert len(back) == len(poses)
    np.testing.assert_allclose(back[["x_x", "y_x"]].to_numpy(), back[["x_y", "y_y"]].to_numpy(), rtol=0, atol=1e-9)
    dh = (back.heading_x - back.heading_y + 180) % 360 - 180
    assert np.abs(dh).max() < 1e-9
    code, _, err = run_cli(capsys, "make-pairs", "--root", d, "--city", city, "--split", "cross_area",
                           "--mode", "random", "--out", tmp_path / "rp.csv")
    assert code == 0, err
    code, _, err = run_cli(capsys, "localize", "--root", d, "--city", city, "--split", "cross_area",
                           "--pairs", tmp_path / "rp.csv", "--estimator", "oracle", "--no-progress",
                           "--out", tmp_path / "LOCR.csv")
    assert code == 0, err
    # the estimate's lat/lon (the tile's tl_pos.txt geography, the shifted frame undone) lie
    # loc_err_m from the panorama's lat/lon, for positives and random wrong tiles alike; the
    # tile's UTM m/px against the generator's metres sets the relative tolerance
    from _helpers import assert_latlon_is_the_error

    truth = {q.query_id: (q.lat, q.lon) for q in sp.queries}
    mpp_rel = max(abs(q.meters_per_pixel / conf.meters_per_pixel - 1) for q in sp.queries)
    for f in ("LOC.csv", "LOC.single.csv", "LOCR.csv"):
        assert_latlon_is_the_error(pd.read_csv(tmp_path / f, dtype={"query_id": str}), truth, mpp_rel)
    assert not pd.read_csv(tmp_path / "LOCR.csv", dtype={"query_id": str}).positive.all()
    recipe = tmp_path / "r.toml"
    recipe.write_text(f'[dataset]\nroot = "{d}"\ncity = "{city}"\nsplit = "cross_area"\n'
                      '[retrieve]\nencoder = "polar"\ntopk = 3\n[localize]\nestimator = "oracle"\ntopk = 2\n'
                      '[random]\nenabled = true\n')
    code, stdout, err = run_cli(capsys, "run", recipe, "--out", tmp_path / "study")
    assert code == 0, err
    assert "| method |" in stdout


def _copy(d, tmp_path):
    dst = tmp_path / "d"
    shutil.copytree(d, dst)
    return dst


def _first(dst, city):
    line = (dst / "split_slice_loc" / city / "pano_label_balanced.txt").read_text().splitlines()[0]
    name = line.split()[0]
    return name, dress.parse_pano_name(name)["flag"]


@pytest.mark.parametrize("breakit, fragment", [
    (lambda d, c, n, f: (d / c / "sat_img" / f / "tl_pos.txt").unlink(), "tl_pos.txt not found"),
    (lambda d, c, n, f: (d / c / "sat_img" / f / "tl_pos.txt").write_text("12.5\n"), "tl_pos.txt needs two lines"),
    (lambda d, c, n, f: (d / c / "sat_img" / f / "tl_pos.txt").write_text("a b\nc d\n"), "must be numbers"),
    (lambda d, c, n, f: (d / c / "depth" / "North" / f"{n[:-4]}.depthmap.jpg").unlink(), "depth map of"),
    (lambda d, c, n, f: shutil.copy(d / c / "panorama" / n, d / c / "depth" / "North" / f"{n[:-4]}.depthmap.jpg"),
     "expected 1/4 in each axis"),
    (lambda d, c, n, f: (d / c / "panorama" / n).unlink(), "not found"),
    (lambda d, c, n, f: _rename_line(d, c, n, n.replace(",2026", "")), "not six comma-separated fields"),
])
def test_bad_input_is_named_and_skip_bad_skips(worlds, tmp_path, capsys, breakit, fragment):
    conf, _, d = worlds
    city = conf.cities[0]
    dst = _copy(d, tmp_path)
    name, flag = _first(dst, city)
    breakit(dst, city, name, flag)
    out = tmp_path / "LOC.csv"
    args = ["localize", "--root", dst, "--city", city, "--split", "cross_area", "--estimator", "oracle", "--no-progress"]
    code, _, err = run_cli(capsys, *args, "--out", out)
    lines = err.strip().splitlines()
    assert code != 0 and len(lines) == 1 and fragment in lines[0], err
    assert not out.exists()
    code, _, err = run_cli(capsys, *args, "--skip-bad", "--out", out)
    assert code == 0 and "skipped" in err, err
    assert len(pd.read_csv(out)) == 3


def _rename_line(d, c, old, new):
    p = d / "split_slice_loc" / c / "pano_label_balanced.txt"
    p.write_text(p.read_text().replace(old, new, 1))


def test_find_coor_scene_points(worlds, tmp_path):
    """The public find_coor's per-slice scene points (its 20-m UTM box, its degree steps) agree
    with this project's scene_positions (a 20-m circle in the tile's metres) relabelled into our
    order, to the windows' difference: the box admits points to 28 m, the circle to 20 m, and this
    world's 256-px panoramas have a 64 x 32 depth map whose coarse pixels move a slice's mean by up
    to ~2 m (measured 1.8 m; on 1024-px panoramas <= 0.8 m): bound 2.5 m. With no depth
    the public default is 80 px from the tile centre along the slice (slice 0 of rand = 0 looks
    south: straight down the tile)."""
    import cv2

    from slicecli.datasets import load_depth
    from slicecli.slicing import SliceConf, roll_panorama, scene_positions

    conf, _, d = worlds
    sp = read_split(d, conf.cities[0], "cross_area")
    shape = (conf.pano_height, conf.pano_width)
    S = sp.tile_size
    for q in sp.queries:
        geo = dress.TileGeo.from_file(q.positive.path.parent / "tl_pos.txt", S)
        rot = q.o_rand * 45.0
        pub = dress.find_coor_scene(q.depth_path, shape, geo, q.lon, q.lat, rot, 12, 90.0, 30.0, 128)
        depth, h = roll_panorama(load_depth(q.depth_path, shape=shape), rot)
        ours, _ = scene_positions(depth, SliceConf(size=128), (S / 2, S / 2), q.meters_per_pixel, h, S)
        gap = np.hypot(*(pub[(np.arange(12) + 6) % 12] - ours).T) * q.meters_per_pixel
        assert gap.max() < 2.5, gap
    blank = tmp_path / "none.depthmap.jpg"
    cv2.imwrite(str(blank), np.full((shape[0] // 4, shape[1] // 4), 255, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 100])
    q = sp.queries[0]
    geo = dress.TileGeo.from_file(q.positive.path.parent / "tl_pos.txt", S)
    pts = dress.find_coor_scene(blank, shape, geo, q.lon, q.lat, 0.0, 4, 90.0, 30.0, 16)
    c = S / 2
    np.testing.assert_allclose(pts, [[c, c + 80], [c - 80, c], [c, c - 80], [c + 80, c]], atol=1e-9)


def test_layout_is_forced_on_every_command_and_does_not_leak(worlds, tmp_path, capsys):
    import os

    conf, v, d = worlds
    city = conf.cities[0]
    for cmd in (["retrieve", "--encoder", "polar"], ["make-pairs", "--mode", "random"]):
        code, _, err = run_cli(capsys, *cmd, "--root", d, "--layout", "vigor", "--city", city, "--split", "cross_area",
                               "--out", tmp_path / f"{cmd[0]}.csv")
        assert code != 0 and "splits" in err and "not found" in err  # read as VIGOR: no splits/ folder
        assert "SLICECLI_LAYOUT" not in os.environ
        code, _, err = run_cli(capsys, *cmd, "--root", d, "--layout", "dress-d", "--city", city, "--split", "cross_area",
                               "--out", tmp_path / f"{cmd[0]}.csv")
        assert code == 0, err
    recipe = tmp_path / "r.toml"
    recipe.write_text(f'[dataset]\nroot = "{d}"\ncity = "{city}"\nsplit = "cross_area"\nlayout = "vigor"\n'
                      '[localize]\nestimator = "oracle"\n')
    code, _, err = run_cli(capsys, "run", recipe, "--out", tmp_path / "s")
    assert code != 0 and "not found" in err and "SLICECLI_LAYOUT" not in os.environ


def test_layout_geometry_agrees_between_layouts(worlds):
    """Each layout's geometry (datasets.get_layout): the camera pixel of a query in its positive
    tile maps back to the query's lat/lon (within 0.5 px, UTM's scale against the generator's
    local metres), the camera pixel in another query's tile inverts pixel_latlon, and the tile
    centres of tile_centres are list_tiles' (DReSS-D: through tl_pos.txt) and the names'
    (VIGOR)."""
    from slicecli.datasets import get_layout, tile_centres, tile_ids
    from slicecli.geo import haversine_m

    conf, v, d = worlds
    city = conf.cities[-1]
    for root, name in ((v, "vigor"), (d, "dress-d")):
        sp = read_split(root, city, "cross_area")
        lay = get_layout(sp.info.layout)
        assert lay.name == name == sp.info.layout
        info = sp.info
        for i, q in enumerate(sp.queries):
            mpp = q.meters_per_pixel or info.meters_per_pixel
            lat, lon = lay.pixel_latlon(info, q.positive.name, q.gt_x, q.gt_y, mpp=mpp, tile_shift=q.tile_shift)
            assert float(haversine_m(lat, lon, q.lat, q.lon)) < 0.5 * mpp
            other = sp.queries[(i + 1) % len(sp.queries)].positive
            x, y = lay.camera_pixel(info, q, other.name, other.path)
            lat2, lon2 = lay.pixel_latlon(info, other.name, x, y, mpp=mpp, tile_shift=q.tile_shift)
            assert float(haversine_m(lat2, lon2, q.lat, q.lon)) < 0.5 * mpp
        ids, _, lat, lon = tile_ids(root, city)
        clat, clon = tile_centres(ids, name, root=root, city=city, tile_size=info.tile_size)
        assert clat.shape == (len(ids),) and clon.shape == (len(ids),)
        np.testing.assert_array_equal(clat, lat)
        np.testing.assert_array_equal(clon, lon)


def test_the_utm_box_keeps_the_points_projecting_every_point_keeps(worlds, monkeypatch):
    """find_coor's 20-m UTM box decided mostly without projecting (dress.UtmBox): points drawn
    around the camera, a third of them within 0.1 um to 10 cm of the box's edges (where the
    linearisation's ~0.1 mm error would misplace some), must be kept
    exactly as projecting each one keeps them, also with a Jacobian off by 1 % (the check falls
    back to projecting all); and find_coor_scene (points beyond 30 m dropped first) gives the
    numbers of projecting every valid point, bit for bit."""
    conf, _, d = worlds
    sp = read_split(d, conf.cities[0], "cross_area")
    S = sp.tile_size
    rng = np.random.default_rng(0)
    for q in sp.queries:
        geo = dress.TileGeo.from_file(q.positive.path.parent / "tl_pos.txt", S)
        t = dress._transformer(geo.epsg)
        x0, y0 = t.transform(q.lon, q.lat)
        box = dress.UtmBox(t, q.lon, q.lat, x0, y0, 20.0)
        n = 30000
        e, nn = rng.uniform(-35, 35, n), rng.uniform(-35, 35, n)
        edge = rng.random(n) < 0.33  # pushed to within 0.1 um - 10 cm of an edge (log-uniform)
        side = rng.choice([-1.0, 1.0], n)
        gap = rng.choice([-1.0, 1.0], n) * 10.0 ** rng.uniform(-7, -1, n)
        e = np.where(edge, side * (20.0 + gap), e)
        lon, lat = q.lon + e / geo.lon_ratio, q.lat + nn / geo.lat_ratio
        want = box.exact(lon, lat)[0]
        assert 0 < want.sum() < n
        assert np.array_equal(box.inside(lon, lat), want)
        box.J *= 1.01  # a linearisation that is off: the check must catch it
        assert np.array_equal(box.inside(lon, lat), want)
    shape = (conf.pano_height, conf.pano_width)
    q = sp.queries[0]
    geo = dress.TileGeo.from_file(q.positive.path.parent / "tl_pos.txt", S)
    got = [dress.find_coor_scene(q.depth_path, shape, geo, q.lon, q.lat, r, 12, 90.0, 30.0, 128) for r in (0.0, 17.5)]
    monkeypatch.setattr(dress.UtmBox, "inside", lambda self, lon, lat: self.exact(lon, lat)[0])
    monkeypatch.setattr(dress, "PRUNE_M", np.inf)  # every valid point projected: the public code
    want = [dress.find_coor_scene(q.depth_path, shape, geo, q.lon, q.lat, r, 12, 90.0, 30.0, 128) for r in (0.0, 17.5)]
    for g, w in zip(got, want):
        assert np.array_equal(g, w)
