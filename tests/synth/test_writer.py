"""synth -> files in the VIGOR layout -> reader: the truth survives the round trip."""
import hashlib
import shutil
import json

import numpy as np
import pandas as pd
import pytest

from slicecli import synth
from slicecli.datasets.vigor import camera_pixel_from_latlon, load_depth, read_split
from slicecli.errors import SlicecliError
from slicecli.synth.config import make_config
from slicecli.synth.pano import ray_angles
from slicecli.synth.world import generate_world

from _helpers import run_cli

TINY = {"world_size_m": 200.0, "panos_per_city": 4, "pano_width": 256, "pano_height": 128}


def digest(root):
    h = {}
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return h


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    conf = make_config("sample", "medium", dict(TINY, seed=7))
    root = tmp_path_factory.mktemp("tiny")
    synth.main(conf, root, progress=False)
    return conf, root


def test_layout_and_meta(tiny):
    conf, root = tiny
    for i, city in enumerate(conf.cities):
        meta = json.loads((root / city / "meta.json").read_text())
        assert meta["meters_per_pixel"] == conf.meters_per_pixel and meta["tile_size"] == conf.tile_size_px
        assert meta["seed"] == 7 and meta["preset"] == "sample" and meta["camera_height_m"] == 2.5
        assert meta["cross_area_role"] == ("train" if i == 0 else "test")
        n = int(np.floor(200.0 / (conf.tile_size_px * conf.meters_per_pixel / 2))) - 1
        sats = (root / "splits" / city / "satellite_list.txt").read_text().split()
        assert len(sats) == n * n == meta["n_tiles"]
        assert sorted(sats) == sorted(p.name for p in (root / city / "satellite").iterdir())
        tr = (root / "splits" / city / "same_area_balanced_train.txt").read_text().splitlines()
        te = (root / "splits" / city / "same_area_balanced_test.txt").read_text().splitlines()
        allp = (root / "splits" / city / "pano_label_balanced.txt").read_text().splitlines()
        assert len(tr) == len(te) == 2 and sorted(tr + te) == sorted(allp)
        assert all(len(line.split()) == 13 for line in allp)


def test_round_trip_camera_pixel(tiny):
    conf, root = tiny
    S = conf.tile_size_px
    for city in conf.cities:
        truth = pd.read_csv(root / city / "poses.csv").set_index("panoid")
        sp = read_split(root, city, "cross_area")
        assert len(sp) == conf.panos_per_city and sp.meters_per_pixel == conf.meters_per_pixel
        for q in sp:
            t = truth.loc[q.query_id]
            # offsets == generator truth
            assert q.positive.name == t["positive"]
            assert abs(q.gt_x - t["gt_x"]) < 1e-3 and abs(q.gt_y - t["gt_y"]) < 1e-3
            # offsets == lat/lon of the names, for the positive and every semi-positive
            for tile in q.tiles:
                x, y = camera_pixel_from_latlon(q, tile, sp.info)
                assert abs(x - tile.x) < 1.0 and abs(y - tile.y) < 1.0
                assert 0 <= tile.x <= S and 0 <= tile.y <= S
            # the positive's central quarter holds the camera
            assert abs(q.gt_x - S / 2) <= S / 4 + 1e-6 and abs(q.gt_y - S / 2) <= S / 4 + 1e-6
            assert len({t.name for t in q.tiles}) == 4
            assert q.heading_deg == 0.0 and q.depth_path is not None


def test_stored_depth_reprojects_onto_surfaces(tiny):
    conf, root = tiny
    world = generate_world(conf, 0)
    truth = pd.read_csv(root / "SynthA" / "poses.csv")
    az, el = ray_angles(conf.pano_width, conf.pano_height)
    d = np.stack(np.broadcast_arrays(np.cos(el)[:, None] * np.sin(az)[None], -np.cos(el)[:, None] * np.cos(az)[None],
                                     np.sin(el)[:, None]), -1)
    sp = read_split(root, "SynthA", "cross_area")
    hits = 0
    for q in sp:
        t = truth.set_index("panoid").loc[q.query_id]
        cam = np.array([t["east_m"], -t["north_m"], t["height_m"]])
        depth = load_depth(q.depth_path, sp.info.depth_unit_m)
        assert depth.shape == (conf.pano_height, conf.pano_width)
        P = d * depth[..., None] + cam
        valid = depth > 0
        # Everything drawn is ground (z = 0), a facade, a car, a trunk or a canopy; the first two
        # are checked exactly: ground to the centimetre quantisation ...
        low = valid & (el[:, None] < 0) & (np.abs(P[..., 2]) < 0.05)
        assert low.sum() > 0.3 * valid.sum()
        # ... and points above 5 m that are not canopy lie on a building outline.
        up = valid & (P[..., 2] > 5.0)
        pts = P[up][:, :2]
        p0, p1 = world.wall_p0, world.wall_p1
        e = p1 - p0
        qd = pts[:, None, :] - p0[None]
        s = np.clip(np.einsum("nmk,mk->nm", qd, e) / np.einsum("mk,mk->m", e, e), 0, 1)
        dist = np.linalg.norm(qd - s[..., None] * e[None], axis=-1).min(axis=1)
        tree_d = np.abs(np.linalg.norm(P[up][:, None, :] - np.c_[world.tree_xy, world.tree_zc][None], axis=-1)
                        - world.tree_r[None]).min(axis=1) if len(world.tree_r) else np.full(len(pts), np.inf)
        on_facade = dist < 0.05
        assert (on_facade | (tree_d < 0.05)).all()
        hits += on_facade.sum()
    assert hits > 100


def test_identical_bytes_for_identical_arguments(tiny, tmp_path, capsys):
    conf, root = tiny
    sets = [f"--set={k}={json.dumps(v)}" for k, v in TINY.items()]
    code, out, err = run_cli(capsys, "synth", "--preset", "sample", "--seed", "7", "--out", tmp_path,
                             "--no-progress", *sets)
    assert code in (0, None), err
    assert digest(tmp_path) == digest(root)
    # Another seed changes the content: the same city, tile for tile under the same names (the
    # tile grid depends on the size, not the seed), has other pixels
    other = make_config("sample", "medium", dict(TINY, seed=8))
    synth.main(other, tmp_path / "o", progress=False)
    a, b = digest(tmp_path / "o"), digest(root)
    tiles = [k for k in b if k.startswith("SynthA/satellite/")]
    assert tiles and all(k in a for k in tiles)
    assert sum(a[k] != b[k] for k in tiles) > len(tiles) // 2


def test_rerun_keeps_a_finished_city_and_refuses_other_settings(tiny):
    conf, root = tiny
    before = {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()}
    synth.main(conf, root, progress=False)  # the same command again: nothing to do
    assert {p: p.stat().st_mtime_ns for p in root.rglob("*") if p.is_file()} == before
    with pytest.raises(SlicecliError, match="other settings.*--overwrite"):
        synth.main(make_config("sample", "medium", dict(TINY, seed=8)), root, progress=False)


def test_a_half_written_city_is_redone(tiny, tmp_path):
    """An interrupted synth leaves its marker in the city it was writing; the same command
    again removes that city and writes it anew: the same bytes as an uninterrupted run."""
    conf, root = tiny
    part = tmp_path / "part"
    shutil.copytree(root, part)
    city = conf.cities[-1]
    victims = sorted((part / city / "panorama").iterdir())[1:]
    for v in victims:
        v.unlink()
    (part / city / "meta.json").unlink()
    (part / city / ".synth-incomplete").write_text("interrupted")
    synth.main(conf, part, progress=False)
    assert digest(part) == digest(root)
    # a folder without meta.json and without the marker is not ours: refused, not removed
    (part / city / "meta.json").unlink()
    with pytest.raises(SlicecliError, match="--overwrite"):
        synth.main(conf, part, progress=False)


def test_cli_bad_parameter_is_one_line(tmp_path, capsys):
    code, out, err = run_cli(capsys, "synth", "--preset", "sample", "--out", tmp_path, "--set", "nope=1")
    assert code == 2
    assert err.strip().splitlines() == ["error: unknown synth parameter 'nope'"]
