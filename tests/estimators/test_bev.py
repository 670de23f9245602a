"""bev on a flat textured world rendered exactly: the matcher must find the camera and heading,
and the slice scene points must fall on the slice rays (so OSA-CVL accepts)."""

import math

import numpy as np
import pytest

from slicecli import osa
from slicecli.estimators import PairInput
from slicecli.estimators.bev import BevConf, BevEstimator
from slicecli.slicing import SliceConf
from slicecli.synth import flat

MPP, S, CAM_H = 0.275, 256, 2.5


def textured_tile(seed=0):
    return flat.textured_tile(S, seed)


def render_flat_pano(tile, cam_xy, heading):
    return flat.render_flat_pano(tile, cam_xy, heading, MPP, CAM_H)


@pytest.mark.parametrize("cam, heading", [((128.0, 128.0), 0.0), ((110.0, 150.0), 25.0), ((140.0, 120.0), -33.0)])
def test_flat_world_is_recovered(cam, heading):
    tile = textured_tile()
    pano = render_flat_pano(tile, cam, heading)
    est = BevEstimator(BevConf())
    item = PairInput("q", "t", pano, tile, MPP, CAM_H, 0.0, 50.0, SliceConf(n=12))
    poses, ss = est.run(item)
    d = lambda a, b: abs((a - b + 180) % 360 - 180)  # noqa: E731
    # single shot: the whole ground disc
    assert math.hypot(ss.x - cam[0], ss.y - cam[1]) * MPP < 0.5
    assert d(ss.heading, heading) < 2.0
    assert ss.score > 0.7
    # every slice finds the camera and the heading
    cams = poses.extra["camera"]
    assert np.median(np.hypot(*(cams - cam).T)) * MPP < 0.5
    assert max(d(h, heading) for h in poses.heading) < 3.0
    # scene points lie on the slice rays: OSA-CVL accepts and recovers the camera
    res = osa.estimate(poses.xy, poses.heading)
    assert res.accepted and res.lg_nfa < -5
    assert math.hypot(*(res.xy - cam)) * MPP < 0.5
    # the scene point is ahead of the camera along the slice's central ray (footprint centroid)
    u = np.stack([np.sin(np.radians(heading + 30.0 * np.arange(12))), -np.cos(np.radians(heading + 30.0 * np.arange(12)))], 1)
    ahead = ((poses.xy - np.asarray(cam)) * u).sum(1) * MPP
    assert np.all((ahead > 5) & (ahead < 20))


def test_wrong_tile_gives_low_scores_and_no_meaningful_result():
    tile = textured_tile(0)
    other = textured_tile(1)
    pano = render_flat_pano(tile, (128.0, 128.0), 10.0)
    est = BevEstimator(BevConf())
    poses, ss = est.run(PairInput("q", "t", pano, other, MPP, CAM_H, 0.0, 50.0, SliceConf(n=12)))
    good, _ = est.run(PairInput("q", "t", pano, tile, MPP, CAM_H, 0.0, 50.0, SliceConf(n=12)))
    assert ss.score < 0.5
    assert np.median(poses.score) < np.median(good.score) - 0.3
    assert not osa.estimate(poses.xy, poses.heading).accepted


def test_conf_errors():
    from slicecli.errors import SlicecliError

    with pytest.raises(SlicecliError, match="unknown bev setting"):
        BevConf.from_dict({"range": 10})
    with pytest.raises(SlicecliError, match="channels"):
        BevConf.from_dict({"channels": "rgb"})
