"""The training-free ``polar`` encoder."""
import numpy as np
import pytest

from slicecli.errors import SlicecliError
from slicecli.retrieval.encoders import EncoderContext, PolarEncoder, PolarSettings, make_encoder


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
