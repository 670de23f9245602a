"""The shared hard-negative pools against closed form: camera pixels from lat/lon, the
outside-by-a-margin rule, pools that never hold the camera, and the seeded null points."""
from pathlib import Path

import numpy as np
import pytest

from slicecli.errors import SlicecliError
from slicecli.learned.negatives import NegativeTile, camera_pixels, negative_pools, null_points, outside

ROOT = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"


def test_camera_pixels_and_outside_in_closed_form():
    from slicecli.geo import local_to_latlon

    # a tile centred 30 m east and 20 m north of the camera: the camera is 30 m west, 20 m south
    lat, lon = local_to_latlon(30.0, 20.0, 40.0, -75.0)
    cam = camera_pixels([40.0], [-75.0], [lat], [lon], 0.5, 100)
    # the projection's cos(lat) is the tile centre's, 20 m north of the camera's: 60 px east
    # change by 60 * tan(40 deg) * 20 m / 6371 km = 1.6e-4 px at most
    assert np.allclose(cam[0, 0], [50 - 60, 50 + 40], atol=2e-4), "camera pixel off the local projection"
    assert outside(cam, 100, 0.05)[0, 0] and not outside(cam, 100, 0.15)[0, 0], "margin is a share of the side"


def test_pools_hold_only_tiles_without_the_camera():
    from slicecli.datasets import read_split

    pools = negative_pools(ROOT, ["SynthA"], "same_area_train", ring=1.5, margin=0.3)
    sp = read_split(ROOT, "SynthA", "same_area_train")
    q = sp.queries[0]
    pool = pools[("SynthA", q.query_id)]
    assert pool and all(t.kind == "ring" for t in pool)
    S = sp.info.tile_size
    for t in pool:
        cam = np.array([q.gt_x, q.gt_y]) + t.offset
        assert ((cam < -0.3 * S) | (cam > S - 1 + 0.3 * S)).any(), "a negative that holds the camera"
        assert (np.abs(cam - S / 2) <= 1.5 * S).all(), "a negative beyond the ring"


def test_null_points_are_uniform_in_the_tile_and_seeded_by_the_pair():
    a = null_points("q", "t", 500, 128)
    assert a.shape == (500, 2) and (a >= 0).all() and (a < 128).all(), "null points outside the tile"
    assert np.array_equal(a, null_points("q", "t", 500, 128)), "the same pair must get the same points"
    assert not np.allclose(a, null_points("q", "t2", 500, 128)), "another pair must get other points"
    # uniform: the mean of 1000 U(0, 128) draws is 64 +- 3 sigma (sigma = 128 / sqrt(12 * 1000) = 1.17)
    assert abs(a.mean() - 64.0) < 3.5, "null points are not uniform over the tile"


def _random_vigor_city(root: Path, rng, n_tiles=40, n_queries=23, S=64, mpp=0.5):
    """A VIGOR-layout city with tiles at random centres (a 150 m square) and cameras at random
    pixels of random positive tiles; every image file is one 1 x 1 PNG (only its existence and
    structure are read). Returns the RET.csv path of random near misses."""
    import io
    import json

    from PIL import Image

    from slicecli.geo import local_to_latlon

    buf = io.BytesIO()
    Image.new("RGB", (1, 1)).save(buf, format="PNG")
    png = buf.getvalue()
    city, sat, pan, spl = root / "C", root / "C" / "satellite", root / "C" / "panorama", root / "splits" / "C"
    for d in (sat, pan, spl):
        d.mkdir(parents=True)
    (city / "meta.json").write_text(json.dumps({"tile_size": S, "meters_per_pixel": mpp}))
    lat, lon = local_to_latlon(rng.uniform(0, 150, n_tiles), rng.uniform(0, 150, n_tiles), 40.0, -75.0)
    names = [f"satellite_{a!r}_{b!r}.png" for a, b in zip(lat.tolist(), lon.tolist())]
    for n in names:
        (sat / n).write_bytes(png)
    (spl / "satellite_list.txt").write_text("\n".join(names) + "\n")
    lines, ret = [], ["query_id,rank,ref_id"]
    for i in range(n_queries):
        t = names[int(rng.integers(n_tiles))]
        x, y = rng.uniform(1, S - 1, 2).tolist()
        qlat, qlon = local_to_latlon((x - S / 2) * mpp, (S / 2 - y) * mpp, *map(float, t[10:-4].split("_")))
        pano = f"q{i},{float(qlat)!r},{float(qlon)!r},.jpg"
        (pan / pano).write_bytes(png)
        lines.append(" ".join([pano] + [f"{t} {y - S / 2!r} {S / 2 - x!r}"] * 4))
        ret += [f"q{i},{r},{names[int(j)]}" for r, j in enumerate(rng.integers(n_tiles, size=7), start=1)]
    (spl / "same_area_balanced_train.txt").write_text("\n".join(lines) + "\n")
    (root / "ret.csv").write_text("\n".join(ret) + "\n")
    return root / "ret.csv"


def test_pools_in_query_blocks_equal_the_dense_form(tmp_path):
    """negative_pools computes the camera pixels of a block of queries at a time; on a random city
    its pools (tiles, order, offsets bit for bit) must equal the dense (Q, N, 2) form of the
    definition computed here, for blocks that split the queries unevenly and for one block."""
    from slicecli.datasets import read_split
    from slicecli.datasets.vigor import list_tiles

    rng = np.random.default_rng(7)
    ret = _random_vigor_city(tmp_path, rng)
    ring, margin, topk = 1.5, 0.3, 5
    sp = read_split(tmp_path, "C", "same_area_train")
    ids, paths, tlat, tlon = list_tiles(tmp_path, "C")
    S, qs = sp.info.tile_size, sp.queries
    cam = camera_pixels([q.lat for q in qs], [q.lon for q in qs], tlat, tlon, sp.info.meters_per_pixel, S)
    out, near = outside(cam, S, margin), np.abs(cam - S / 2).max(axis=-1) <= ring * S
    miss = {}
    for row in ret.read_text().splitlines()[1:]:
        qid, rank, ref = row.split(",")
        if int(rank) <= topk:
            miss.setdefault(qid, []).append(ids.index(ref))
    dense = {}
    for qi, q in enumerate(qs):
        own = np.array([q.gt_x, q.gt_y])
        lst = [NegativeTile(str(paths[j]), tuple(cam[qi, j] - own), "ring") for j in np.flatnonzero(near[qi] & out[qi])]
        lst += [NegativeTile(str(paths[j]), tuple(cam[qi, j] - own), "retrieval") for j in miss[q.query_id] if out[qi, j]]
        dense[("C", q.query_id)] = lst
    assert sum(t.kind == "ring" for v in dense.values() for t in v) > 0, "the random case has no ring negatives"
    assert sum(t.kind == "retrieval" for v in dense.values() for t in v) > 0, "the random case has no near misses"
    for block in (1, 5, 256):
        pools = negative_pools(tmp_path, ["C"], "same_area_train", ring=ring, margin=margin, retrieval=str(ret),
                               topk=topk, block=block)
        assert pools == dense, f"blocks of {block} queries give other pools than the dense form"


def test_mined_false_positives_pool_as_sliceloc_not_again_as_near_misses(tmp_path):
    """neg_mined: a LOC.csv's accepted pairs whose tile misses the camera join the pool as
    ``sliceloc`` (in the LOC file's order) and leave the ``retrieval`` list; accepted pairs whose
    tile holds the camera (a semi-positive localised right) and rejected pairs do not; without
    the file the pools are unchanged."""
    from slicecli.datasets import read_split
    from slicecli.datasets.vigor import list_tiles

    rng = np.random.default_rng(7)
    ret = _random_vigor_city(tmp_path, rng)
    sp = read_split(tmp_path, "C", "same_area_train")
    ids, paths, tlat, tlon = list_tiles(tmp_path, "C")
    S, qs = sp.info.tile_size, sp.queries
    cam = camera_pixels([q.lat for q in qs], [q.lon for q in qs], tlat, tlon, sp.info.meters_per_pixel, S)
    out = outside(cam, S, 0.3)
    base = negative_pools(tmp_path, ["C"], "same_area_train", retrieval=str(ret))
    # per query: its first 3 near misses accepted, plus one tile holding the camera accepted and
    # one missing tile rejected
    rows, want = ["query_id,ref_id,lg_nfa,accepted"], {}
    for qi, q in enumerate(qs):
        near = [t for t in base[("C", q.query_id)] if t.kind == "retrieval"][:3]
        inside = int(np.flatnonzero(~out[qi])[0])
        rejected = int(np.flatnonzero(out[qi])[-1])
        for t in near:
            rows.append(f"{q.query_id},{Path(t.path).name},-2.5,true")
        rows += [f"{q.query_id},{ids[inside]},-1.0,true", f"{q.query_id},{ids[rejected]},0.5,false"]
        want[q.query_id] = near
    (tmp_path / "loc_C.csv").write_text("\n".join(rows) + "\n")
    pools = negative_pools(tmp_path, ["C"], "same_area_train", retrieval=str(ret), mined=str(tmp_path / "loc_{city}.csv"))
    assert sum(len(v) for v in want.values()) > 0, "the random case mined nothing"
    for key, pool in pools.items():
        fooled = [t for t in pool if t.kind == "sliceloc"]
        mined_paths = {t.path for t in want[key[1]]}
        assert [t.path for t in fooled] == [t.path for t in want[key[1]]], "not the accepted tiles without the camera"
        assert [t.offset for t in fooled] == [t.offset for t in want[key[1]]], "a mined tile's camera offset is off"
        rest = [t for t in base[key] if t.path not in mined_paths or t.kind == "ring"]
        assert [t for t in pool if t.kind != "sliceloc"] == rest, "mined tiles must leave the near-miss list only"
    with pytest.raises(SlicecliError, match="accepted"):
        (tmp_path / "bad_C.csv").write_text("query_id,ref_id\nq0,x\n")
        negative_pools(tmp_path, ["C"], "same_area_train", mined=str(tmp_path / "bad_{city}.csv"))


def test_the_slice_families_share_one_pool_conf(monkeypatch):
    """ccvpe's and bev-net's train confs take the pool settings from NegativePoolConf (declared
    once: they had been copied into both, free to drift), with flat --set keys, and build their
    pools through it with the same arguments."""
    from dataclasses import fields

    pytest.importorskip("torch")
    from slicecli.learned.bevnet.train import BevNetTrainConf, split_overrides
    from slicecli.learned.ccvpe.train import CCVPETrainConf
    from slicecli.learned import negatives

    pool_keys = {f.name for f in fields(negatives.NegativePoolConf)}
    for cls in (CCVPETrainConf, BevNetTrainConf):
        assert issubclass(cls, negatives.NegativePoolConf)
        assert not pool_keys & set(cls.__dict__.get("__annotations__", {})), f"{cls.__name__} redeclares pool keys"
    _, train = split_overrides({"neg_ring": 2.0, "neg_topk": 3})
    assert train == {"neg_ring": 2.0, "neg_topk": 3}
    calls = []
    monkeypatch.setattr(negatives, "negative_pools", lambda *a, **kw: calls.append((a, kw)) or {})
    conf = BevNetTrainConf(neg_ring=2.0, neg_retrieval="R_{city}.csv")
    conf.negative_pools("root", ["A"], "train", mined="L_{city}.csv")
    conf.negative_pools("root", ["A"], "val", near_misses=False)
    assert calls == [(("root", ["A"], "train"), dict(ring=2.0, margin=0.3, topk=5, retrieval="R_{city}.csv",
                                                   mined="L_{city}.csv")),
                     (("root", ["A"], "val"), dict(ring=2.0, margin=0.3, topk=5, retrieval=None, mined=None))]


def _by_name(pools):
    return {k[1]: sorted((Path(t.path).name, t.kind, t.offset) for t in v) for k, v in pools.items()}


def test_pools_for_any_layout_with_tile_centres(tmp_path):
    """The sample city converted to the table layout (the same tiles, centres and m/px in
    tiles.csv) gives the VIGOR pools exactly: the layout's own tile list and per-tile m/px, not
    VIGOR's tile names (the pools refused every layout but VIGOR)."""
    from slicecli.datasets.table_tools import convert

    convert(ROOT, tmp_path / "table", layout="vigor", cities=["SynthA"])
    vig = negative_pools(ROOT, ["SynthA"], "same_area_train", ring=1.5, margin=0.3)
    tab = negative_pools(tmp_path / "table", ["SynthA"], "same_area_train", ring=1.5, margin=0.3)
    assert vig and _by_name(tab) == _by_name(vig)
    # a table dataset whose tiles have no centre: one line saying what is missing
    tiles = tmp_path / "table" / "SynthA" / "tiles.csv"
    head, *rows = tiles.read_text().splitlines()
    cols = head.split(",")
    blank = [",".join("" if c in ("lat", "lon") else v for c, v in zip(cols, r.split(","))) for r in rows]
    (tmp_path / "table" / "SynthA" / "tiles.csv").write_text("\n".join([head, *blank]) + "\n")
    with pytest.raises(SlicecliError, match="need the tiles' centres"):
        negative_pools(tmp_path / "table", ["SynthA"], "same_area_train")


def test_pools_on_dress_d_miss_the_camera(tmp_path):
    """DReSS-D (tiles registered by tl_pos.txt corners in UTM, the evaluation's tile shift): every
    negative misses the camera by its own layout's geometry (DressLayout.camera_pixel, which the
    pools approximate by the local projection around the centre: within 1 px here)."""
    from slicecli import synth
    from slicecli.datasets import get_layout, read_split
    from slicecli.synth.config import make_config

    # DReSS-D has one tile per panorama: a 400-m world of 6, and a ring of 3 tile sides, to have neighbours
    conf = make_config("sample", "medium", {"world_size_m": 400.0, "panos_per_city": 6, "pano_width": 256,
                                            "pano_height": 128, "seed": 5})
    synth.main(conf, tmp_path / "dress", progress=False, layout="dress-d")
    city = conf.cities[0]
    pools = negative_pools(tmp_path / "dress", [city], "cross_area", ring=3.0, margin=0.3)
    sp = read_split(tmp_path / "dress", city, "cross_area")
    lay, S = get_layout("dress-d"), sp.info.tile_size
    n = 0
    for q in sp.queries:
        for t in pools[(city, q.query_id)]:
            exact = np.array(lay.camera_pixel(sp.info, q, Path(t.path).parent.name + "/" + Path(t.path).name, t.path))
            raw = exact - np.asarray(q.tile_shift)  # the stored tile's frame
            assert ((raw < -0.3 * S + 1) | (raw > S - 1 + 0.3 * S - 1)).any(), "a negative that holds the camera"
            own = np.array([q.gt_x, q.gt_y])
            assert np.allclose(own + np.asarray(t.offset), exact, atol=1.0), (exact, own + np.asarray(t.offset))
            n += 1
    assert n > 0
