"""Aerial rasterisation against closed forms on a hand-made world."""
import numpy as np

from slicecli.synth import world as W
from slicecli.synth.raster import render_tile, render_topdown, sun_shadow_vector
from slicecli.synth.world import world_from_parts


def test_roof_ground_and_shadow_pixels():
    # A 10 m x 10 m, 20 m high box centred 5 m east of the tile centre; sun due south at 45 deg,
    # so the shadow falls north, 20 m long.
    world = world_from_parts(buildings=[([(0, -5), (10, -5), (10, 5), (0, 5)], 20.0)], sun=(180.0, 45.0))
    np.testing.assert_allclose(sun_shadow_vector((180.0, 45.0)), [0.0, -1.0], atol=1e-12)
    S, mpp = 200, 0.25
    img = render_tile(world, (0.0, 0.0), S, mpp, texture=0.0, shadow_strength=0.5).astype(int)

    def px(x, y):
        return img[int(round(S / 2 + y / mpp)), int(round(S / 2 + x / mpp))]

    roof = np.round(world.bld_roof[0]).astype(int)
    np.testing.assert_array_equal(px(5, 0), roof)  # inside the footprint
    np.testing.assert_array_equal(px(2, 3), roof)
    np.testing.assert_array_equal(px(-5, 0), W.ASPHALT)  # west of it: lit ground
    np.testing.assert_array_equal(px(5, -15), np.array(W.ASPHALT) // 2)  # in the shadow, north
    np.testing.assert_array_equal(px(5, 10), W.ASPHALT)  # south of it: lit
    # The window convention: pixel (c, r) shows world (x0 + c mpp, y0 + r mpp).
    win = render_topdown(world, 4.0, -1.0, 8, 8, mpp, texture=0.0)
    assert (win == roof).all()


def test_ground_capture_has_no_roofs_but_the_same_ground():
    world = world_from_parts(buildings=[([(0, -5), (10, -5), (10, 5), (0, 5)], 20.0)], sun=(180.0, 45.0))
    a = render_topdown(world, -20, 10, 40, 10, 0.5, capture="aerial", texture=0.0)
    g = render_topdown(world, -20, 10, 40, 10, 0.5, capture="ground", texture=0.0)
    assert np.array_equal(a, g)  # south of the box: plain lit ground in both
    g2 = render_topdown(world, 2.0, -2.0, 8, 8, 0.5, capture="ground", texture=0.0)
    assert not (g2 == np.round(world.bld_roof[0]).astype(np.uint8)).all(axis=-1).any()
