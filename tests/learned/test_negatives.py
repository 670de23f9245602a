"""The shared hard-negative pools against closed form: camera pixels from lat/lon, the
outside-by-a-margin rule, pools that never hold the camera, and the seeded null points."""
from pathlib import Path

import numpy as np

from slicecli.learned.negatives import camera_pixels, negative_pools, null_points, outside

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
