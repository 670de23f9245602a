"""Slicing (SPEC section 2): pinhole geometry, wrap-around, scene-position truth, rotations."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slicecli import slicing
from slicecli.errors import SlicecliError
from slicecli.slicing import SliceConf

W, H = 1024, 512


def pano_with_dot(az, elev, value=255):
    """A north-aligned panorama, black except a 5x5 dot at (azimuth, elevation) in deg."""
    img = np.zeros((H, W), np.uint8)
    u = int(round(W / 2 + W * az / 360.0)) % W
    v = int(round((90 - elev) * H / 180.0 - 0.5))
    for du in range(-2, 3):
        img[v - 2:v + 3, (u + du) % W] = value
    return img


def expected_pixel(rel_az, elev, conf):
    """Where a direction (relative azimuth, elevation) lands in the slice: the pinhole model."""
    a, e, p = map(math.radians, (rel_az, elev, conf.pitch))
    x = math.sin(a) * math.cos(e)
    up = math.sin(e)
    fw = math.cos(a) * math.cos(e)
    yu = up * math.cos(p) + fw * math.sin(p)
    zf = fw * math.cos(p) - up * math.sin(p)
    f = (conf.size / 2) / math.tan(math.radians(conf.hfov) / 2)
    return f * x / zf + (conf.size - 1) / 2, -f * yu / zf + (conf.size - 1) / 2


def centroid(img):
    ys, xs = np.nonzero(img > 60)
    w = img[ys, xs].astype(float)
    return (xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()


@pytest.mark.parametrize("i, rel_az, elev", [(0, 0.0, -30.0), (3, 20.0, -10.0), (7, -30.0, -50.0), (11, 10.0, 5.0)])
def test_slice_geometry_matches_the_pinhole_model(i, rel_az, elev):
    conf = SliceConf(n=12, size=256)
    az = 360.0 * i / 12 + rel_az
    sl = slicing.make_slices(pano_with_dot(az, elev), conf)
    assert sl.shape == (12, 256, 256)
    cx, cy = centroid(sl[i])
    ex, ey = expected_pixel(rel_az, elev, conf)
    assert abs(cx - ex) < 1.0 and abs(cy - ey) < 1.0
    # with 90-deg HFoV at 30-deg spacing neighbours overlap (more so looking down, where a
    # pinhole spans more azimuth), but the far side never sees it
    seen = [k for k in range(12) if sl[k].max() > 60]
    assert i in seen and all(min((k - i) % 12, (i - k) % 12) <= 3 for k in seen)


def test_wrap_around_at_the_seam():
    # azimuth 180 is column 0 / W-1: slice 6 of 12 looks straight at the seam
    conf = SliceConf(n=12, size=128, pitch=0.0)
    pano = np.zeros((H, W, 3), np.uint8)
    pano[:, :W // 2] = (0, 0, 255)  # west half red
    pano[:, W // 2:] = (255, 0, 0)  # east half blue
    sl = slicing.make_slices(pano, conf)[6]
    # looking south, east (blue) is on the left and west (red) on the right, no seam artefact
    assert (sl[:, :60, 0] > 200).all() and (sl[:, :60, 2] < 50).all()
    assert (sl[:, 68:, 2] > 200).all() and (sl[:, 68:, 0] < 50).all()


def test_roll_panorama_heading():
    pano = pano_with_dot(90.0, 0.0)  # a dot due east
    rolled, heading = slicing.roll_panorama(pano, 30.0)
    k = round(30 / 360 * W)
    assert heading == pytest.approx(360.0 * k / W)
    # in the rolled panorama the centre column faces `heading`; east is 90 - heading to its right
    u = np.nonzero(rolled.max(axis=0))[0].mean()
    assert (u - W / 2) * 360 / W == pytest.approx(90.0 - heading, abs=0.5)
    _, h2 = slicing.roll_panorama(pano, -30.0)
    assert h2 == pytest.approx(360 - 360.0 * k / W)


def wall_depth(distance_m, cols):
    """Depth of a vertical wall at horizontal distance D seen in columns ``cols`` (range
    = D / cos(elevation)); everything else is sky."""
    v = np.arange(H)
    elev = 90 - 180 * (v + 0.5) / H
    d = np.zeros((H, W), np.float32)
    ok = np.abs(elev) < 60
    for c in cols:
        d[ok, c] = distance_m / np.cos(np.radians(elev[ok]))
    return d


def test_scene_position_of_a_wall_straight_ahead():
    conf = SliceConf(n=12, size=256, window_m=20.0)
    # a narrow wall 10 m due east (slice 3 of 12 looks east)
    u0 = W // 2 + W // 4
    depth = wall_depth(10.0, range(u0 - 1, u0 + 2))
    xy, count = slicing.scene_positions(depth, conf, (320.0, 320.0), 0.1, psi=0.0, tile_size=640)
    assert count[3] > 0
    # 10 m east = 100 px in +x; the +-1 column spread shortens it by less than 0.1 %
    assert xy[3] == pytest.approx([420.0, 320.0], abs=0.2)
    # slices that see nothing fall back to 80 px along their central azimuth
    assert count[0] == 0
    assert xy[0] == pytest.approx([320.0, 240.0], abs=1e-9)
    a = math.radians(360.0 * 7 / 12)
    assert xy[7] == pytest.approx([320 + 80 * math.sin(a), 320 - 80 * math.cos(a)], abs=1e-9)


def test_scene_position_window_and_heading():
    conf = SliceConf(n=4, size=128, window_m=20.0)
    u0 = W // 2  # due north in a north-aligned panorama
    far = wall_depth(30.0, range(u0 - 1, u0 + 2))
    xy, count = slicing.scene_positions(far, conf, (100.0, 100.0), 0.5, psi=0.0, tile_size=640)
    assert count[0] == 0  # beyond the 20 m window: fallback
    xy, count = slicing.scene_positions(far, SliceConf(n=4, size=128, window_m=None), (100.0, 100.0), 0.5)
    assert xy[0] == pytest.approx([100.0, 40.0], abs=0.2)  # 30 m north = 60 px up
    # the same depth read as a panorama with heading 90: its centre column faces east
    xy, _ = slicing.scene_positions(far, SliceConf(n=4, size=128, window_m=None), (100.0, 100.0), 0.5, psi=90.0)
    assert xy[0] == pytest.approx([160.0, 100.0], abs=0.2)


@settings(max_examples=40, deadline=None)
@given(angle=st.floats(0, 360), x=st.floats(0, 640), y=st.floats(0, 640))
def test_rotation_restoration_is_the_identity(angle, x, y):
    p = np.array([x, y])
    q = slicing.rotate_points(p, angle, 640)
    assert np.allclose(slicing.restore_points(q, angle, 640), p, atol=1e-9)
    # distances to the centre are kept, and azimuths turn clockwise by `angle`
    c = np.array([320.0, 320.0])
    assert np.linalg.norm(q - c) == pytest.approx(np.linalg.norm(p - c), abs=1e-9)
    if np.linalg.norm(p - c) > 1:
        az = lambda v: math.degrees(math.atan2(v[0], -v[1]))  # noqa: E731
        d = (az(q - c) - az(p - c) - angle) % 360
        assert min(d, 360 - d) < 1e-6


def test_rotate_tile_moves_pixels_where_rotate_points_says():
    tile = np.zeros((201, 201), np.float32)
    tile[40:43, 120:123] = 1.0
    rot = slicing.rotate_tile(tile, 90.0)
    ys, xs = np.nonzero(rot > 0.3)
    got = np.array([xs.mean(), ys.mean()])
    want = slicing.rotate_points([121.0, 41.0], 90.0, 201)
    assert np.allclose(got, want, atol=0.6)
    # the reference rotation turns slice i's direction to the fixed azimuth (90 deg)
    for i in range(12):
        ang = slicing.reference_rotation_deg(i, 12, prior_heading=10.0)
        assert (10.0 + 30.0 * i + ang) % 360 == pytest.approx(90.0)


def test_conf_validation():
    with pytest.raises(SlicecliError, match="n must be >= 3"):
        SliceConf(n=2)
    with pytest.raises(SlicecliError, match="unknown slicing setting"):
        SliceConf.from_dict({"slices": 12})


# --- the slice-loc convention (the public preprocessing, SPEC 5.6) ---------------------------
def public_maps(W, H, size, fov, pitch, theta):
    """An independent transcription of the public crop_panorama_image maths, step by step and in
    float32 as it runs: a pixel grid (row -> x, column -> y, z = -1), a rotation by theta about
    x, a Rodrigues rotation by -pitch about the turned axis (0, cos theta, sin theta), then
    asin / atan2 to panorama rows and columns."""
    th, ph = math.radians(theta), math.radians(pitch)
    half = math.tan(math.radians(fov) / 2)
    pix = 2 * half / size
    x = np.tile(np.arange(size, dtype=np.float32), (size, 1)).T * pix + pix / 2 - half
    y = np.tile(np.arange(size, dtype=np.float32), (size, 1)) * pix + pix / 2 - half
    z = -np.ones((size, size), np.float32)
    vec = np.stack([x.ravel(), y.ravel(), z.ravel()]).astype(np.float32)
    ct, st_ = math.cos(th), math.sin(th)
    r1 = np.array([[1, 0, 0], [0, ct, -st_], [0, st_, ct]], np.float32)
    ax, ay, az = 0.0, ct, st_
    c, s = math.cos(ph), -math.sin(ph)
    r2 = np.array([[c + ax * ax * (1 - c), ax * ay * (1 - c) - az * s, ax * az * (1 - c) + ay * s],
                   [ay * ax * (1 - c) + az * s, c + ay * ay * (1 - c), ay * az * (1 - c) - ax * s],
                   [az * ax * (1 - c) - ay * s, az * ay * (1 - c) + ax * s, c + az * az * (1 - c)]], np.float32)
    vec = r2.dot(r1.dot(vec))
    vec /= np.sqrt((vec ** 2).sum(axis=0))
    rows = (np.arcsin(vec[0]) + math.pi / 2) / math.pi * H
    cols = np.mod(np.arctan2(vec[1], -vec[2]), 2 * math.pi) / (2 * math.pi) * W
    return cols.reshape(size, size), rows.reshape(size, size)


@pytest.mark.parametrize("theta", [0.0, 37.5, 180.0, 300.0])
def test_sliceloc_maps_equal_the_public_maths(theta):
    import cv2

    ours = slicing.sliceloc_maps(256, 128, 48, 90.0, 30.0, theta)
    ref = public_maps(256, 128, 48, 90.0, 30.0, theta)
    for a, b in zip(ours, ref):
        d = np.abs(a - b)
        d = np.minimum(d, 256 - d)  # a column at the seam may read 0 or 256
        assert d.max() < 2e-3  # float32 rounding of the public arithmetic on coordinates <= 256
    # the images: a smooth panorama (<= 2 grey levels per px), so cv2's 1/32-px interpolation
    # steps leave at most one grey level between the two tables
    u = np.arange(256)[None, :, None]
    v = np.arange(128)[:, None, None]
    pano = (127 + 100 * np.sin(2 * np.pi * u / 256 + np.array([0, 1, 2])) * np.cos(np.pi * v / 128)).astype(np.uint8)
    conf = SliceConf(n=4, size=48, convention="slice-loc")
    k = int(theta // 90) if theta % 90 == 0 else None
    if k is not None:
        mine = slicing.make_slices(pano, conf)[k]
        theirs = cv2.remap(pano, *ref, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        assert np.abs(mine.astype(int) - theirs).max() <= 1


def test_sliceloc_slice_centres_closed_form():
    """Slice i of an odd-sized slice-loc cut is centred on column (360 i/n + rotation)/360 W and
    on the row of the pitch; its azimuth is psi + 180 + 360 i/n + rotation."""
    n, rot, psi = 6, 12.5, 20.0
    for i in range(n):
        col, row = slicing.sliceloc_maps(W, H, 33, 90.0, 30.0, 360.0 * i / n + rot)
        assert col[16, 16] == pytest.approx(((360.0 * i / n + rot) / 360.0 * W) % W, abs=1e-3)
        assert row[16, 16] == pytest.approx((30.0 + 90.0) / 180.0 * H, abs=1e-3)
    az = slicing.slice_azimuths(n, psi, "slice-loc", rot)
    np.testing.assert_allclose(az, (psi + 180.0 + rot + 60.0 * np.arange(n)) % 360.0)


def test_sliceloc_scene_offsets_are_ours_relabelled():
    """Both conventions cast the same pinhole rays (pixel centres at (c + 1/2) 2t/S - t =
    (c - (S-1)/2) / f): slice-loc slice i is our slice (i + n/2) mod n. With a constant range the
    mean ground offset points along the slice's azimuth."""
    depth = np.full((128, 256), 10.0, np.float32)
    n = 8
    ours, c1 = slicing.scene_offsets(depth, SliceConf(n=n, size=32), psi=15.0)
    pub, c2 = slicing.scene_offsets(depth, SliceConf(n=n, size=32, convention="slice-loc"), psi=15.0)
    k = (np.arange(n) + n // 2) % n
    np.testing.assert_allclose(pub, ours[k], atol=1e-9)
    assert (c1 == 32 * 32).all() and (c2 == 32 * 32).all()
    direction = np.degrees(np.arctan2(pub[:, 0], pub[:, 1])) % 360.0
    d = (direction - slicing.slice_azimuths(n, 15.0, "slice-loc")) % 360.0
    assert np.all(np.minimum(d, 360.0 - d) < 1e-6)


def test_sliceloc_conf_and_presets():
    assert slicing.PRESETS["slice-loc"] == SliceConf(n=12, hfov=90, vfov=90, pitch=30, size=512, convention="slice-loc")
    assert slicing.PRESETS["default"].convention == "project"
    with pytest.raises(SlicecliError, match="convention"):
        SliceConf(convention="other")
    with pytest.raises(SlicecliError, match="rotation"):
        slicing.make_slices(np.zeros((8, 16, 3), np.uint8), SliceConf(n=4, size=8), rotation=5.0)
