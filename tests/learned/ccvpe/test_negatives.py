"""The no-match target and the hard negatives of ``tiny-match`` against closed form: camera
pixels from lat/lon, a marker of a negative tile landing where the target says, the label
"no location in this tile" exactly when the camera (or the target) is outside the net's tile,
the orientation bin of a known roll, and the extra bin's loss."""
import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from learned._small import fixed_batch, small_conf  # noqa: E402
from slicecli.learned.ccvpe.negatives import (NegativeTile, add_match_targets, camera_pixels,  # noqa: E402
                                              negative_pools, outside)

ROOT = Path(__file__).resolve().parents[3] / "sample_data" / "vigor_synth"


def test_camera_pixels_and_outside_in_closed_form():
    from slicecli.geo import local_to_latlon

    # a tile centred 30 m east and 20 m north of the camera: the camera is 30 m west, 20 m south
    lat, lon = local_to_latlon(30.0, 20.0, 40.0, -75.0)
    cam = camera_pixels([40.0], [-75.0], [lat], [lon], 0.5, 100)
    # the projection's cos(lat) is the tile centre's, 20 m north of the camera's: 60 px east
    # change by 60 * tan(40 deg) * 20 m / 6371 km = 1.6e-4 px at most
    assert np.allclose(cam[0, 0], [50 - 60, 50 + 40], atol=2e-4), "camera pixel off the local projection"
    assert outside(cam, 100, 0.05)[0, 0] and not outside(cam, 100, 0.15)[0, 0], "margin is a share of the side"


def _sample(net, S=64, n=4, cam=(32.0, 32.0)):
    """A hand-made slice_samples dict: tiles of zeros, truth points inside the positive tile."""
    T = net.tile_size
    return {"angles": np.array([0.0, 90.0, 180.0, 270.0])[:n], "truth_xy": np.array([[20.0, 30.0]] * n),
            "tiles": np.zeros((n, T, T, 3), np.uint8), "shifts": np.zeros((n, 2), np.int64),
            "target": np.zeros((n, 2))}, np.asarray(cam)


def test_marker_of_a_negative_tile_lands_on_its_target_and_the_label_is_no_match(tmp_path):
    import cv2

    from slicecli.learned.ccvpe.negatives import to_output

    net = small_conf(out_size=32)  # out_size == tile_size: output px = net px
    S = 64
    # the negative tile lies 60 px east of the positive: the camera (32, 32) is at (-28, 32)
    # there, outside; the truth point (70, 30) at (10, 30), inside, where the marker is
    off = (-60.0, 0.0)  # camera px in the negative = camera px in the positive + off
    s, cam = _sample(net, S)
    s["truth_xy"] = np.array([[70.0, 30.0]] * 4)  # (70, 30) + off = (10, 30): inside the negative tile
    img = np.zeros((S, S, 3), np.uint8)
    cv2.circle(img, (10, 30), 3, (255, 255, 255), -1)
    path = tmp_path / "neg.png"
    cv2.imwrite(str(path), img)
    pool = [NegativeTile(str(path), off, "ring")]
    add_match_targets(s, cam, S, net, pool=pool, share=0.999999, shift_frac=0.25, rng=np.random.default_rng(1))
    assert s["negative"].all()
    for i in range(4):
        g = s["tiles"][i, ..., 0].astype(float)
        ys, xs = np.nonzero(g > 0.5 * g.max())
        w = g[ys, xs]
        centre = np.array([(xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()])
        # the disc is drawn about the pixel (10, 30): its image after rotation, resize and shift
        assert np.allclose(centre, s["target"][i], atol=0.75), f"slice {i}: marker at {centre}, target {s['target'][i]}"
    # the camera (-28, 32) lies outside the negative tile: no match, although the target is inside
    expect_cam = to_output(np.array([[32.0 - 60, 32.0]] * 4), s["angles"], s["shifts"], S, net.tile_size, 32)
    assert np.allclose(s["camera"], expect_cam)
    assert not s["match"].any(), "a tile without the camera must be labelled no-match"


def test_positive_matches_unless_its_target_or_camera_leaves_the_tile():
    net = small_conf(out_size=32)
    s, cam = _sample(net)
    s["target"] = np.array([[5.0, 5.0], [40.0, 5.0], [5.0, 5.0], [5.0, -1.0]])
    add_match_targets(s, cam, 64, net)
    assert s["match"].tolist() == [True, False, True, False] and not s["negative"].any()
    s, _ = _sample(net)
    s["target"] = np.array([[5.0, 5.0]] * 4)
    add_match_targets(s, (100.0, 32.0), 64, net)  # the camera outside the positive tile
    assert not s["match"].any()


def test_orientation_bin_of_a_known_roll():
    """Every slice of a panorama rolled by r looks along 90 + r in its rotated tile (the
    reference rotation aims it at 90 deg by the prior): bin round((90 + r) K / 360) mod K."""
    from slicecli.learned.ccvpe.data import slice_samples
    from slicecli.learned.records import records_from_split
    from slicecli.slicing import SliceConf

    rec = records_from_split(ROOT, "SynthA", "same_area_train")[0]
    net = small_conf()
    K = net.orientation_bins
    for r in (0.0, 45.0, -80.0):
        s = slice_samples(rec, SliceConf(n=4), net, rotation=r, supervision="camera")
        roll = 360.0 * round(r / 360.0 * 1024) / 1024  # whole columns of the 1024-px panorama
        assert np.allclose((s["azimuth"] - (90.0 + roll) + 180) % 360 - 180, 0.0, atol=1e-9)
        k = np.round(torch.from_numpy(s["azimuth"]) / (360.0 / K)).long() % K
        assert (k == round((90.0 + roll) * K / 360.0) % K).all()


def test_no_match_loss_is_the_extra_bins_cross_entropy():
    from slicecli.learned.ccvpe.model import CCVPENet, no_match_probability
    from slicecli.learned.ccvpe.train import CCVPETrainConf, compute_losses

    conf = small_conf(no_match=True)
    torch.manual_seed(0)
    net = CCVPENet(conf)
    slices, tiles, target, az = fixed_batch(conf)
    out = net(slices, tiles)
    match = torch.zeros(len(target), dtype=torch.bool)
    tc = CCVPETrainConf(w_nce=0.3, w_ori=0.7)
    total, terms = compute_losses(out, target, az, tc, conf, match)
    hm = out["heatmap"].reshape(len(target), -1)
    lse = torch.logsumexp(torch.cat([hm, out["no_match"][:, None]], 1), 1)
    expect = (lse - out["no_match"]).mean()  # -log p(no match), every sample; nothing else
    assert math.isclose(float(total.detach()), float(expect.detach()), rel_tol=1e-6)
    assert terms["nce"] == 0.0 and terms["ori"] == 0.0
    p = no_match_probability(out)
    assert torch.allclose(p, torch.exp(out["no_match"] - lse))
    # the fresh head starts near even odds against a flat heatmap (its bias: log H W)
    assert math.isclose(float(net.head_match[-1].bias.detach()), 2 * math.log(conf.out_size), rel_tol=1e-6)  # float32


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
