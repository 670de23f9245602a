"""Panorama rendering against closed forms and against the world it was cast in."""
import numpy as np
import pytest

from slicecli.synth.config import make_config
from slicecli.synth.pano import BUILDING, CANOPY, GROUND, SKY, ray_angles, render_panorama
from slicecli.synth.world import generate_world, sample_cameras, world_from_parts

H_CAM = 2.5


def rays(width, height):
    az, el = ray_angles(width, height)
    d = np.stack(np.broadcast_arrays(np.cos(el)[:, None] * np.sin(az)[None], -np.cos(el)[:, None] * np.cos(az)[None],
                                     np.sin(el)[:, None]), -1)
    return az, el, d


def test_lone_wall_closed_form():
    # A 10 m high box whose west wall is the line x = 10 m; the camera at the origin.
    world = world_from_parts(buildings=[([(10, -5), (20, -5), (20, 5), (10, 5)], 10.0)])
    W, H = 512, 256
    r = render_panorama(world, (0.0, 0.0), width=W, height=H, cam_h=H_CAM)
    az, el, _ = rays(W, H)
    u = W // 2 + W // 4  # azimuth 90 deg: east, straight at the wall
    assert az[u] == pytest.approx(np.pi / 2)
    top = np.arctan2(10.0 - H_CAM, 10.0)
    bottom = np.arctan2(-H_CAM, 10.0)
    wall = (el < top) & (el > bottom)
    np.testing.assert_allclose(r.depth[wall, u], 10.0 / np.cos(el[wall]), rtol=1e-5)
    assert (r.label[wall, u] == BUILDING).all()
    assert (r.label[el > top, u] == SKY).all() and (r.depth[el > top, u] == 0).all()
    grd = el < bottom
    np.testing.assert_allclose(r.depth[grd, u], H_CAM / np.sin(-el[grd]), rtol=1e-5)
    assert (r.label[grd, u] == GROUND).all()
    # North-aligned: the centre column looks north, where there is nothing but ground and sky.
    assert (r.label[: H // 2, W // 2] == SKY).all() and (r.label[H // 2:, W // 2] == GROUND).all()


def test_taller_building_behind_shows_above():
    # A 4 m wall at 10 m in front of a 30 m wall at 30 m: the far one fills the band between.
    world = world_from_parts(buildings=[([(10, -3), (12, -3), (12, 3), (10, 3)], 4.0),
                                        ([(30, -20), (40, -20), (40, 20), (30, 20)], 30.0)])
    W, H = 512, 256
    r = render_panorama(world, (0.0, 0.0), width=W, height=H, cam_h=H_CAM)
    _, el, _ = rays(W, H)
    u = W // 2 + W // 4
    near_top, far_top = np.arctan2(4 - H_CAM, 10), np.arctan2(30 - H_CAM, 30)
    band = (el > near_top) & (el < far_top)
    np.testing.assert_allclose(r.depth[band, u], 30.0 / np.cos(el[band]), rtol=1e-5)
    low = (el < near_top) & (el > np.arctan2(-H_CAM, 10))
    np.testing.assert_allclose(r.depth[low, u], 10.0 / np.cos(el[low]), rtol=1e-5)


def test_tree_canopy_points_lie_on_the_sphere():
    world = world_from_parts(trees=[(0.0, -8.0, 3.0, 6.0)])
    r = render_panorama(world, (0.0, 0.0), width=512, height=256, cam_h=H_CAM)
    _, _, d = rays(512, 256)
    m = r.label == CANOPY
    assert m.sum() > 200
    P = d[m] * r.depth[m][:, None] + np.array([0.0, 0.0, H_CAM])
    np.testing.assert_allclose(np.linalg.norm(P - np.array([0.0, -8.0, 6.0]), axis=1), 3.0, atol=1e-3)


def test_depth_reprojects_onto_ground_and_facades():
    conf = make_config("sample", "easy", {"occlusion": 0.0, "park_fraction": 0.0, "parking_fraction": 0.0})
    world = generate_world(conf, 0)
    cams = sample_cameras(world, 2, np.random.default_rng(1), 40.0, 460.0)
    W, H = 256, 128
    _, _, d = rays(W, H)
    for cam in cams:
        r = render_panorama(world, cam, width=W, height=H, cam_h=H_CAM)
        assert set(np.unique(r.label)) <= {SKY, GROUND, BUILDING}
        P = d * r.depth[..., None] + np.array([cam[0], cam[1], H_CAM])
        g = r.label == GROUND
        np.testing.assert_allclose(P[g][:, 2], 0.0, atol=1e-6)
        b = r.label == BUILDING
        assert b.sum() > 100
        wall = r.obj[b]
        p0, p1 = world.wall_p0[wall], world.wall_p1[wall]
        e = p1 - p0
        q = P[b][:, :2] - p0
        # Distance from each point to its wall's line, and its position along the wall.
        dist = np.abs(q[:, 0] * e[:, 1] - q[:, 1] * e[:, 0]) / np.hypot(e[:, 0], e[:, 1])
        s = np.einsum("ij,ij->i", q, e) / np.einsum("ij,ij->i", e, e)
        assert dist.max() < 1e-6 * 300
        assert s.min() > -1e-6 and s.max() < 1 + 1e-6
        z = P[b][:, 2]
        assert z.min() > -1e-6 and (z <= world.bld_height[world.wall_bld[wall]] + 1e-6).all()
        assert (r.depth[r.label == SKY] == 0).all()


def test_render_is_deterministic():
    conf = make_config("sample")
    w1, w2 = generate_world(conf, 1), generate_world(conf, 1)
    a = render_panorama(w1, (100.0, 100.0), width=256, height=128)
    b = render_panorama(w2, (100.0, 100.0), width=256, height=128)
    assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth, b.depth)


_RENDER_DIGEST = """
import hashlib, numpy as np
from slicecli.synth.pano import Appearance, render_panorama
from slicecli.synth.world import world_from_parts
world = world_from_parts(buildings=[([(10, -5), (20, -5), (20, 5), (10, 5)], 10.0),
                                    ([(-30, 8), (-12, 8), (-12, 30), (-30, 30)], 18.0)],
                         trees=[(0.0, -14.0, 3.0, 6.0)])
h = hashlib.sha256()
for k, gamma in enumerate((0.87, 0.93, 1.06, 1.14)):
    look = Appearance(gain=(1.04, 0.97, 1.01), gamma=gamma, season="autumn" if k % 2 else "summer")
    h.update(render_panorama(world, (1.5 * k, -2.0), width=1024, height=512, look=look).rgb.tobytes())
print(h.hexdigest())
"""


def test_render_is_the_same_on_the_avx2_and_avx512_paths():
    # A seed names a city only if every machine draws the same pixels: numpy's float32 power took
    # another loop on AVX-512 (~20 % of values an ulp off libm's powf), and cities rendered on the
    # AVX-512 machines differed from the AVX2 ones (2 of the sample's 48 panorama JPEGs). Four
    # panoramas with light changes, rendered once on this CPU's numpy loops and once with its
    # AVX-512 loops switched off, must be the same bytes.
    import os
    import subprocess
    import sys

    found = np.show_config(mode="dicts")["SIMD Extensions"]["found"]  # what this CPU gives numpy
    avx512 = [f for f in found if f == "X86_V4" or f.startswith("AVX512")]
    if not avx512:
        pytest.skip("this CPU has no AVX-512 loops in numpy: both runs would take the same ones")
    off = " ".join(avx512)

    def digest(env_extra):
        env = {**os.environ, **env_extra}
        out = subprocess.run([sys.executable, "-c", _RENDER_DIGEST], env=env, capture_output=True, text=True, check=True)
        return out.stdout.strip()

    assert digest({"NPY_DISABLE_CPU_FEATURES": ""}) == digest({"NPY_DISABLE_CPU_FEATURES": off})
