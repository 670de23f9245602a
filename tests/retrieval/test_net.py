"""The ``polar-tiny`` retrieval layout: the tile's polar resampling onto the panorama's azimuth
grid (closed form), its consistency with the pair augmentation, two backbones, the
layout-keeping head, and the same encoding in training and in ``LearnedEncoder``."""
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.learned.runtime import imagenet_tensor  # noqa: E402
from slicecli.retrieval import net, train  # noqa: E402
from slicecli.retrieval.imageio import read_rgb, resize_rgb  # noqa: E402

# small, fast: 16 x 64 panorama grid, 32 px tiles
SMALL = {"pano_size": [16, 64], "tile_size": 32, "widths": [8, 16], "depths": [1, 1], "groups": 4, "dim": 16,
         "jitter": 0.0}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _conf(**kw):
    return net.make_conf("polar-tiny", {**SMALL, **kw})


def _model(**kw):
    torch.manual_seed(0)
    return net.make_model(_conf(**kw))


def _polar(m, tile):
    """(T, T, 3) uint8 tile -> (H, W, 3) float polar image in 0..255 (undo the normalisation)."""
    x = torch.from_numpy(np.ascontiguousarray(tile)).permute(2, 0, 1)[None].float()
    with torch.no_grad():
        return m.polar(x)[0].permute(1, 2, 0).numpy()


def test_polar_pixels_closed_form():
    c = _conf()
    H, W = c.pano_size
    T = c.tile_size
    x, y = net.polar_pixels(c)
    assert x.shape == (H, W) and y.shape == (H, W)
    # column j looks at 360 (j + 0.5 - W/2) / W deg; row i at radius (T/2)(1 - (i + 0.5)/H)
    j_east = W // 2 + W // 4  # azimuth 90 + 360 * 0.5 / W (half a column east of due east)
    a = math.radians(360.0 * (j_east + 0.5 - W / 2) / W)
    r = T / 2 * (1 - 0.5 / H)  # top row: the outermost ring
    assert x[0, j_east] == pytest.approx(T / 2 + r * math.sin(a))
    assert y[0, j_east] == pytest.approx(T / 2 - r * math.cos(a))
    # bottom row: next to the centre; every column's radius is the row's
    rr = np.hypot(x - T / 2, y - T / 2)
    assert np.allclose(rr[-1], T / 2 * 0.5 / H) and np.allclose(rr.std(axis=1), 0, atol=1e-9)
    # the two columns either side of the centre column straddle north (y < T/2, x = T/2 +- eps)
    assert y[0, W // 2] < T / 2 and x[0, W // 2] > T / 2 and x[0, W // 2 - 1] < T / 2
    assert x[0, W // 2] - T / 2 == pytest.approx(T / 2 - x[0, W // 2 - 1])
    g = net.polar_grid(c)
    assert g.shape == (H, W, 2) and g.dtype == np.float32
    assert np.allclose(g[..., 0], 2 * x / T - 1, atol=1e-6) and np.abs(g).max() < 1
    # polar_r_max scales the radii
    x2, y2 = net.polar_pixels(_conf(polar_r_max=0.5))
    assert np.allclose(np.hypot(x2 - T / 2, y2 - T / 2), rr / 2)


def test_ground_rows_follow_the_panorama_geometry():
    c = _conf(polar_rows="ground", tile_span_m=64.0, camera_height_m=2.0)  # 2 m/px in the 32 px tile
    H, W = c.pano_size
    T = c.tile_size
    x, y = net.polar_pixels(c)
    r = np.hypot(x - T / 2, y - T / 2)[:, 0]
    for i in range(H):
        e = 90.0 - 180.0 * (i + 0.5) / H
        want = min(T / 2, 2.0 / math.tan(math.radians(abs(e))) / 2.0)  # metres / (2 m/px)
        assert r[i] == pytest.approx(want, rel=1e-6), i
    assert np.allclose(r, r[::-1])  # mirrored about the horizon
    assert r[H // 2] == r.max() and r[0] == r.min()  # farthest next to the horizon, nearest at the nadir


def test_a_marked_tile_pixel_lands_in_its_azimuth_column_and_radius_row():
    m = _model()
    H, W = m.conf.pano_size
    T = m.conf.tile_size
    for az, dist in ((90.0, 10.0), (-45.0, 12.0), (180.0, 6.0), (0.0, 14.0)):
        tile = np.zeros((T, T, 3), np.uint8)
        # a 2 x 2 px bright block centred on the ground point at (az, dist) px from the centre
        cx = T / 2 + dist * math.sin(math.radians(az))
        cy = T / 2 - dist * math.cos(math.radians(az))
        tile[int(round(cy)) - 1:int(round(cy)) + 1, int(round(cx)) - 1:int(round(cx)) + 1] = 255
        p = _polar(m, tile)[..., 0]
        i, j = np.unravel_index(np.argmax(p), p.shape)
        az_j = 360.0 * (j + 0.5 - W / 2) / W
        r_i = T / 2 * (1 - (i + 0.5) / H)
        assert abs((az_j - az + 180) % 360 - 180) <= 360.0 / W * 1.5, (az, az_j)
        assert abs(r_i - dist) <= T / 2 / H * 1.5, (dist, r_i)


def test_tile_rotation_and_flip_are_column_rolls_and_mirrors_of_the_polar_image():
    """The pair augmentation (rot90 with a panorama roll, flip with a panorama mirror) stays a
    true match after the polar transform: rotating the tile by 90 deg clockwise rolls its polar
    image W/4 columns right, mirroring it mirrors the columns."""
    m = _model()
    W = m.conf.pano_size[1]
    tile = np.random.default_rng(0).integers(0, 255, (m.conf.tile_size,) * 2 + (3,), dtype=np.uint8)
    p = _polar(m, tile)
    assert np.allclose(_polar(m, np.rot90(tile, k=-1)), np.roll(p, W // 4, axis=1), atol=1e-3)
    assert np.allclose(_polar(m, tile[:, ::-1]), p[:, ::-1], atol=1e-3)
    # and augment_pair itself: the polar image of the augmented tile matches the augmented pano
    # when the pano IS the tile's polar image
    pano = np.clip(p, 0, 255).round().astype(np.uint8)
    for seed in range(8):
        pa, ta = train.augment_pair(pano, tile, m.conf, np.random.default_rng(seed))
        assert np.abs(_polar(m, ta) - pa.astype(np.float32)).max() <= 1.0, seed


def test_two_backbones_flatten_head_and_gradients():
    m = _model()
    names = {k.split(".")[0] for k, _ in m.named_parameters()}
    assert names == {"backbone", "tile_backbone", "head", "logit_scale"}
    assert "polar_grid" not in m.state_dict()  # derived from the config, not stored
    # flatten head: (C = 16) x (16/8 = 2 rows) x (64/8 = 8 columns) inputs
    assert m.head.in_features == 16 * 2 * 8
    rng = np.random.default_rng(0)
    P = rng.integers(0, 255, (4, 16, 64, 3), dtype=np.uint8)
    T = rng.integers(0, 255, (4, 32, 32, 3), dtype=np.uint8)
    q, t = m(imagenet_tensor(P), "pano"), m(imagenet_tensor(T), "tile")
    assert q.shape == (4, 16) and t.shape == (4, 16)
    assert torch.allclose(t.norm(dim=1), torch.ones(4), atol=1e-5)
    train.symmetric_infonce(q, t, m.logit_scale).backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, name
    # the views differ: the same tensor through the tile path is not the pano path's result
    x = imagenet_tensor(np.ascontiguousarray(T[:, :16, :32].repeat(2, axis=2)))  # (4, 3, 16, 64)
    assert not torch.allclose(m(x, "pano"), m(torch.nn.functional.interpolate(x, (32, 32)), "tile"))
    with pytest.raises(ValueError, match="view"):
        m(x, "sky")
    # shared=True: one backbone
    assert {k.split(".")[0] for k, _ in _model(shared=True).named_parameters()} == {"backbone", "head",
                                                                                    "logit_scale"}


def test_bad_layout_settings_are_errors():
    with pytest.raises(SlicecliError, match="pool must be"):
        _conf(pool="max")
    with pytest.raises(SlicecliError, match="pool=flatten needs"):
        _conf(tile_polar=False)
    with pytest.raises(SlicecliError, match="polar_r_max"):
        _conf(polar_r_max=0)
    with pytest.raises(SlicecliError, match="unknown retrieval setting.*polar_size"):
        _conf(polar_size=[8, 8])
    # the tiny config keeps its layout: stem/stages at the top level (the shipped checkpoint's keys)
    torch.manual_seed(0)
    tiny = net.make_model(net.make_conf("tiny"))
    assert {k.split(".")[0] for k in tiny.state_dict()} == {"stem", "stages", "head", "logit_scale"}


def test_learned_encoder_encodes_tiles_through_the_polar_tile_path(tmp_path):
    from pathlib import Path

    from slicecli.learned.checkpoint import save_checkpoint
    from slicecli.retrieval.encoders import make_encoder

    m = _model()
    w = tmp_path / "w.pt"
    save_checkpoint(w, m, config={"kind": "retrieval", "model": m.conf.to_dict()}, epoch=0)
    root = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth" / "SynthA"
    tiles = sorted((root / "satellite").glob("*.png"))[:3]
    panos = sorted((root / "panorama").glob("*.jpg"))[:2]
    enc = make_encoder("learned", weights=w, progress=False)
    assert enc.conf.name == "polar-tiny" and enc.conf.tile_polar
    t = enc.encode_tiles(tiles)
    q = enc.encode_queries(panos)
    ref_t = net.embed(m, np.stack([resize_rgb(read_rgb(p), (32, 32)) for p in tiles]), view="tile")
    ref_q = net.embed(m, np.stack([resize_rgb(read_rgb(p), (16, 64)) for p in panos]), view="pano")
    assert np.allclose(t, ref_t, atol=1e-6) and np.allclose(q, ref_q, atol=1e-6)  # (re-normalised rows)


def test_an_empty_weights_setting_means_none():
    """recipes/synth-city.toml names the polar-tiny weights; --set retrieve.weights='""' with
    --set retrieve.encoder='"polar"' runs the training-free encoder instead."""
    from slicecli.recipe import apply_sets
    from slicecli.retrieval import RetrieveConf

    r = apply_sets({"retrieve": {"encoder": "learned", "weights": "w.pt"}},
                   ['retrieve.encoder="polar"', 'retrieve.weights=""'])
    conf = RetrieveConf.from_dict(r["retrieve"])
    assert conf.encoder == "polar" and conf.weights is None


def test_rolled_heads_read_the_final_map_rolled_right_by_a_share_of_its_width():
    """rolled(x, view, R)[j] is the head on the final (C, h, w) map rolled right by j * w / R
    columns: with a head whose output d reads channel d at row 0, column 0, look j reads column
    -j * w / R (mod w) of the map forward() sees; look 0 is forward() itself. A roll the other way,
    a roll of rows or a look order that is not j's would read another column."""
    m = _model()
    rng = np.random.default_rng(1)
    x = {"pano": imagenet_tensor(rng.integers(0, 255, (3, 16, 64, 3), dtype=np.uint8)),
         "tile": imagenet_tensor(rng.integers(0, 255, (3, 32, 32, 3), dtype=np.uint8))}
    with torch.no_grad():
        for view in ("pano", "tile"):
            assert torch.allclose(m.rolled(x[view], view, 4)[0], m(x[view], view), atol=1e-6)
        C, h, w = 16, 2, 8
        m.head.weight.zero_()
        m.head.bias.zero_()
        for d in range(16):
            m.head.weight[d, d * h * w] = 1.0  # channel d, row 0, column 0 (flattened C, h, w)
        for view, feed in (("pano", x["pano"]), ("tile", m.polar(x["tile"]))):
            f = m._features(feed, view)
            assert tuple(f.shape[1:]) == (C, h, w)
            for R in (1, 2, 4):
                got = m.rolled(x[view], view, R)
                assert got.shape == (R, 3, 16)
                for j in range(R):
                    want = torch.nn.functional.normalize(f[:, :, 0, (-j * (w // R)) % w], dim=-1)
                    assert torch.allclose(got[j], want, atol=1e-6), (view, R, j)
    with pytest.raises(ValueError, match="divide"):
        m.rolled(x["pano"], "pano", 3)
    with pytest.raises(ValueError, match="tile_polar"):
        torch.manual_seed(0)
        net.make_model(net.make_conf("tiny")).rolled(x["pano"], "pano", 2)
