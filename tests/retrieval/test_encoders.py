import sys

import numpy as np
import pytest

from slicecli.errors import SlicecliError
from slicecli.retrieval.encoders import (EncoderContext, PolarEncoder, PolarSettings, Sample4GeoEncoder,
                                         diff_state_dict, key_report, load_strict, make_encoder,
                                         unwrap_state_dict)


def _write_pre(d, q, qids, t, tids):
    d.mkdir(parents=True, exist_ok=True)
    np.save(d / "queries.npy", np.asarray(q, np.float32))
    np.save(d / "tiles.npy", np.asarray(t, np.float32))
    (d / "query_ids.txt").write_text("\n".join(qids) + "\n")
    (d / "tile_ids.txt").write_text("\r\n".join(tids))
    return d


# ------------------------------------------------------------------ precomputed

def test_precomputed_round_trip(tmp_path, rng):
    q = rng.normal(size=(3, 5))
    t = rng.normal(size=(4, 5))
    d = _write_pre(tmp_path / "emb", q, ["a", "b,40.0,-75.0,.jpg", "c"], t,
                   ["satellite_1_2.png", "satellite_3_4", "satellite_5_6.png", "satellite_7_8.png"])
    enc = make_encoder("precomputed", weights=d)
    assert enc.dim == 5 and enc.fingerprint().startswith("precomputed:dim=5:")
    got = enc.encode_queries(["x/c,1,2,.jpg", "x/b,40.0,-75.0,.jpg"])
    assert np.allclose(got, q[[2, 1]] / np.linalg.norm(q[[2, 1]], axis=1, keepdims=True), atol=1e-6)
    gt = enc.encode_tiles(["s/satellite_3_4.png", "s/satellite_1_2.png"])
    assert np.allclose(gt[0], t[1] / np.linalg.norm(t[1]), atol=1e-6)
    assert np.allclose(np.linalg.norm(gt, axis=1), 1.0)
    # the fingerprint follows the tile embeddings
    fp = enc.fingerprint()
    t[0, 0] += 1
    _write_pre(d, q, ["a", "b", "c"], t, ["satellite_1_2.png", "satellite_3_4", "satellite_5_6.png",
                                          "satellite_7_8.png"])
    assert make_encoder("precomputed", weights=d).fingerprint() != fp


def test_precomputed_errors(tmp_path, rng):
    with pytest.raises(SlicecliError, match="needs --weights"):
        make_encoder("precomputed")
    with pytest.raises(SlicecliError, match="missing query_ids.txt, tile_ids.txt"):
        d = tmp_path / "half"
        d.mkdir()
        np.save(d / "queries.npy", np.zeros((1, 2)))
        np.save(d / "tiles.npy", np.zeros((1, 2)))
        make_encoder("precomputed", weights=d)
    d = _write_pre(tmp_path / "cnt", rng.normal(size=(3, 4)), ["a", "b"], rng.normal(size=(2, 4)), ["t1", "t2"])
    with pytest.raises(SlicecliError, match=r"query_ids.txt: 2 ids but queries.npy has 3 rows"):
        make_encoder("precomputed", weights=d)
    d = _write_pre(tmp_path / "dim", rng.normal(size=(2, 4)), ["a", "b"], rng.normal(size=(2, 3)), ["t1", "t2"])
    with pytest.raises(SlicecliError, match="dim 4, tiles.npy has dim 3"):
        make_encoder("precomputed", weights=d)
    d = _write_pre(tmp_path / "dup", rng.normal(size=(2, 4)), ["a", "a"], rng.normal(size=(2, 4)), ["t1", "t2"])
    with pytest.raises(SlicecliError, match="duplicate id 'a' .lines 1 and 2"):
        make_encoder("precomputed", weights=d)
    z = rng.normal(size=(2, 4))
    z[1] = 0
    d = _write_pre(tmp_path / "zero", rng.normal(size=(2, 4)), ["a", "b"], z, ["t1", "t2"])
    with pytest.raises(SlicecliError, match="tiles.npy.*1 of 2 rows of tiles.npy are zero"):
        make_encoder("precomputed", weights=d)
    d = _write_pre(tmp_path / "ok", rng.normal(size=(2, 4)), ["a", "b"], rng.normal(size=(2, 4)), ["t1", "t2"])
    enc = make_encoder("precomputed", weights=d)
    with pytest.raises(SlicecliError, match=r"query_ids.txt: 1 of 2 queries have no embedding \(first: zz\)"):
        enc.encode_queries(["zz,1,2,.jpg", "a,1,2,.jpg"])
    with pytest.raises(SlicecliError, match="tile_ids.txt: 1 of 1 tiles"):
        enc.encode_tiles(["satellite_9_9.png"])
    (d / "tiles.npy").write_bytes(b"garbage")
    with pytest.raises(SlicecliError, match="tiles.npy: not a readable .npy"):
        make_encoder("precomputed", weights=d)


# ------------------------------------------------------------------ sample4geo loader

def _torch():
    """torch for the tests below only: the torch-free tests above run without it
    (``make test TORCH=``)."""
    return pytest.importorskip("torch")


def _tiny_net(d=8, record=None):
    """Stand-in for timm convnext_base: same call signature (images -> (B, D) features); with
    ``record`` (a list) it keeps every input batch it sees."""
    torch = _torch()

    class TinyNet(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.stem = torch.nn.Sequential(torch.nn.Conv2d(3, d, 4, 4))
            self.head = torch.nn.Linear(d, d)

        def forward(self, x):
            if record is not None:
                record.append(x.detach().clone())
            return self.head(self.stem(x).mean(dim=(2, 3)))

    return TinyNet()


def TinyNet():  # noqa: N802 (used like the class it builds)
    return _tiny_net()


def _ckpt(model, prefix="model."):
    torch = _torch()
    sd = {prefix + k: v.clone() for k, v in model.state_dict().items()}
    sd["logit_scale"] = torch.tensor(3.0)
    return sd


def test_diff_state_dict_reports_every_problem():
    torch = _torch()
    net = TinyNet()
    own = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    sd = _ckpt(net)
    assert diff_state_dict(own, sd) == ([], [], [])
    del sd["model.head.bias"]
    sd["model.head.extra"] = torch.zeros(2)
    sd["model.stem.0.weight"] = torch.zeros(8, 3, 2, 2)
    missing, unexpected, mism = diff_state_dict(own, sd)
    assert missing == ["model.head.bias"] and unexpected == ["model.head.extra"]
    assert mism == [("model.stem.0.weight", (8, 3, 2, 2), (8, 3, 4, 4))]
    rep = key_report(missing, unexpected, mism)
    assert "1 missing key(s): model.head.bias" in rep and "1 unexpected key(s): model.head.extra" in rep
    assert "model.stem.0.weight [8, 3, 2, 2] vs model [8, 3, 4, 4]" in rep


def test_load_strict_loads_or_names_the_keys(tmp_path):
    torch = _torch()
    src, dst = TinyNet(), TinyNet()
    load_strict(dst, _ckpt(src), path="ck.pth")
    assert torch.equal(dst.head.weight, src.head.weight)
    with pytest.raises(SlicecliError, match=r"ck.pth: checkpoint does not fit .*4 missing.*no key starts with 'model.'"):
        load_strict(TinyNet(), _ckpt(src, prefix="backbone."), path="ck.pth")
    many = _ckpt(src)
    for i in range(9):
        many[f"model.junk{i}"] = torch.zeros(1)
    with pytest.raises(SlicecliError, match=r"9 unexpected key\(s\): model.junk0, .*\(\+4\)"):
        load_strict(TinyNet(), many)


def test_unwrap_state_dict():
    _torch()
    net = TinyNet()
    sd = _ckpt(net)
    ddp = {"module." + k: v for k, v in sd.items()}
    assert set(unwrap_state_dict(ddp)) == set(sd)
    assert set(unwrap_state_dict({"state_dict": sd, "epoch": 3})) == set(sd)
    with pytest.raises(SlicecliError, match="not a state_dict"):
        unwrap_state_dict([1, 2])


def test_sample4geo_encoder_with_a_stand_in_model(tmp_path):
    """The documented input: panoramas resized to 384 x 768, tiles to 384 x 384, RGB, ImageNet
    mean/std; outputs L2-normalised."""
    import cv2

    torch = _torch()
    seen = []
    src = _tiny_net()
    ck = tmp_path / "weights.pth"
    torch.save(_ckpt(src), ck)
    enc = Sample4GeoEncoder(ck, model_factory=lambda: _tiny_net(record=seen), device="cpu", batch_size=2)
    assert enc.dim == 8 and "sample4geo:convnext_base:dim=8" in enc.fingerprint()
    enc.progress = False
    bgr = (10, 100, 200)
    paths = []
    for i in range(3):
        p = tmp_path / f"p{i},1,2,.jpg"
        cv2.imwrite(str(p), np.full((40, 80, 3), bgr, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 100])
        paths.append(p)
    seen.clear()
    e = enc.encode_queries(paths)
    assert e.shape == (3, 8) and np.allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    assert [tuple(x.shape) for x in seen] == [(2, 3, 384, 768), (1, 3, 384, 768)]
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    want = (np.array(bgr[::-1]) / 255.0 - mean) / std  # RGB order, then ImageNet statistics
    got = seen[0][0].mean(dim=(1, 2)).numpy()
    np.testing.assert_allclose(got, want, atol=2 / 255 / 0.224)  # JPEG may move a flat colour by a level or two
    t = tmp_path / "satellite_1_2.png"
    cv2.imwrite(str(t), np.full((64, 64, 3), bgr, np.uint8))
    seen.clear()
    enc.encode_tiles([t])
    assert tuple(seen[0].shape) == (1, 3, 384, 384)
    np.testing.assert_allclose(seen[0][0].mean(dim=(1, 2)).numpy(), want, atol=1e-5)  # PNG: exact
    bad = tmp_path / "bad.pth"
    sd = _ckpt(src)
    sd.pop("model.head.weight")
    torch.save(sd, bad)
    with pytest.raises(SlicecliError, match="bad.pth: checkpoint does not fit.*model.head.weight"):
        Sample4GeoEncoder(bad, model_factory=TinyNet, device="cpu")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(SlicecliError, match="junk.pth: cannot load checkpoint"):
        Sample4GeoEncoder(tmp_path / "junk.pth", model_factory=TinyNet, device="cpu")


def test_sample4geo_without_timm_says_pip_install(tmp_path, monkeypatch):
    torch = _torch()
    ck = tmp_path / "w.pth"
    torch.save({"logit_scale": torch.tensor(1.0)}, ck)
    monkeypatch.setitem(sys.modules, "timm", None)  # import timm -> ImportError
    with pytest.raises(SlicecliError, match="pip install timm"):
        make_encoder("sample4geo", weights=ck)


# ------------------------------------------------------------------ polar

def test_polar_settings_and_shapes(tmp_path):
    import cv2

    with pytest.raises(SlicecliError, match="unknown polar encoder setting.*n_rings"):
        make_encoder("polar", options={"n_rings": 3})
    with pytest.raises(SlicecliError, match="takes no --weights"):
        make_encoder("polar", weights="x")
    enc = PolarEncoder(EncoderContext(tile_size=64, meters_per_pixel=0.5), PolarSettings(n_radii=3, n_azimuths=8))
    enc.progress = False
    rng = np.random.default_rng(0)
    t = tmp_path / "satellite_1_2.png"
    p = tmp_path / "q,1,2,.jpg"
    cv2.imwrite(str(t), rng.integers(0, 255, (64, 64, 3), dtype=np.uint8))
    cv2.imwrite(str(p), rng.integers(0, 255, (64, 128, 3), dtype=np.uint8))
    a, b = enc.encode_tiles([t]), enc.encode_queries([p])
    assert a.shape == b.shape == (1, enc.dim) and enc.dim == 3 * 8 * 5
    assert np.allclose(np.linalg.norm(a, axis=1), 1) and np.allclose(np.linalg.norm(b, axis=1), 1)
    off = PolarEncoder(enc.ctx, PolarSettings(n_radii=3, n_azimuths=8, tile_offsets=2))
    off.progress = False
    assert off.encode_tiles([t]).shape == (1, enc.dim) and "offsets=2x" in off.fingerprint()
    assert off.fingerprint() != enc.fingerprint()
    with pytest.raises(SlicecliError, match="bad.png: image: not a PNG or JPEG file"):
        (tmp_path / "bad.png").write_bytes(b"xx")
        enc.encode_tiles([tmp_path / "bad.png"])


def test_polar_column_convention_matches_the_tile():
    """A tile painted by azimuth and a panorama painted by the same azimuth per column give the same
    descriptor (north = centre column, east = 3/4 W, south = column 0)."""
    S, W, H = 128, 256, 128
    enc = PolarEncoder(EncoderContext(tile_size=S, meters_per_pixel=0.5), PolarSettings(n_radii=2, n_azimuths=16))
    yy, xx = np.mgrid[0:S, 0:S] + 0.5
    az_t = np.degrees(np.arctan2(xx - S / 2, -(yy - S / 2))) % 360
    u = np.arange(W) + 0.5
    az_p = (360 * (u - W / 2) / W) % 360

    def paint(az):
        a = np.radians(az)
        return np.stack([128 + 100 * np.cos(a), 128 + 100 * np.sin(a), 128 + 0 * a], -1).astype(np.uint8)

    tile = paint(az_t)
    pano = np.broadcast_to(paint(az_p)[None], (H, W, 3)).copy()
    d_t = enc.describe(enc.tile_polar(tile))
    d_p = enc.describe(enc.pano_polar(pano))
    cos = d_t @ d_p / np.linalg.norm(d_t) / np.linalg.norm(d_p)
    assert cos > 0.95
    d_rot = enc.describe(enc.pano_polar(np.roll(pano, W // 4, axis=1)))
    assert d_t @ d_rot / np.linalg.norm(d_t) / np.linalg.norm(d_rot) < 0.5
