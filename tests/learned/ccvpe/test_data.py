"""Training targets and inference read-out must use one frame: a perfect prediction of a
training sample's target, read back by the estimator's restore, gives the truth."""
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from learned._small import small_conf  # noqa: E402
from slicecli.learned.ccvpe.data import slice_samples, shift_image  # noqa: E402
from slicecli.learned.ccvpe.estimator import restore  # noqa: E402
from slicecli.learned.records import records_from_split  # noqa: E402
from slicecli.slicing import SliceConf  # noqa: E402

ROOT = Path(__file__).resolve().parents[3] / "sample_data" / "vigor_synth"


@pytest.mark.parametrize("rotation", [0.0, 30.0, -44.0])
def test_slice_targets_read_back_to_the_truth(rotation):
    rec = records_from_split(ROOT, "SynthA", "same_area_train")[1]
    net = small_conf(out_size=64)
    sc = SliceConf(n=6)
    s = slice_samples(rec, sc, net, rotation=rotation, supervision="scene")
    assert s["slices"].shape == (6, net.slice_size, net.slice_size, 3) and s["tiles"].shape[0] == 6
    xy, heading = restore(s["target"], s["azimuth"], s["angles"], 6, rec.tile_size, net)
    assert np.allclose(xy, s["truth_xy"], atol=1e-9)
    d = (heading - s["heading"] + 180.0) % 360.0 - 180.0
    assert np.allclose(d, 0.0, atol=1e-9)
    # the true heading is the prior plus the roll (whole columns), not the prior
    W = 1024
    assert np.isclose((s["heading"] - rec.heading - 360.0 * round(rotation / 360.0 * W) / W + 180) % 360 - 180, 0.0)


def test_camera_supervision_targets_are_the_camera_for_every_slice():
    rec = records_from_split(ROOT, "SynthA", "same_area_train")[0]
    net = small_conf(out_size=64)
    s = slice_samples(rec, SliceConf(n=4), net, rotation=10.0, supervision="camera")
    xy, _ = restore(s["target"], s["azimuth"], s["angles"], 4, rec.tile_size, net)
    assert np.allclose(xy, [[rec.cam_x, rec.cam_y]] * 4, atol=1e-9)


def test_tile_shift_moves_target_and_content_together():
    rec = records_from_split(ROOT, "SynthA", "same_area_train")[0]
    net = small_conf(out_size=32)  # out_size == tile_size: output px = net-tile px
    a = slice_samples(rec, SliceConf(n=4), net, rotation=0.0)
    b = slice_samples(rec, SliceConf(n=4), net, rotation=0.0, shift_frac=0.25, rng=np.random.default_rng(3))
    assert np.abs(b["shifts"]).max() > 0 and np.abs(b["shifts"]).max() <= 8
    assert np.allclose(b["target"] - a["target"], b["shifts"], atol=1e-9)
    for i, (dx, dy) in enumerate(b["shifts"]):
        assert np.array_equal(b["tiles"][i], shift_image(a["tiles"][i], int(dx), int(dy)))
    # every shifted target stays inside the tile
    assert (b["target"] >= 0).all() and (b["target"] <= net.tile_size - 1).all()


def test_training_scene_targets_match_localize_truth():
    # training averages the scene points at 256-px slices (cheap); localize at the full 512
    from slicecli.datasets.vigor import load_depth
    from slicecli.slicing import roll_panorama, scene_positions

    rec = records_from_split(ROOT, "SynthA", "same_area_train")[2]
    s = slice_samples(rec, SliceConf(n=12), small_conf(), rotation=20.0, supervision="scene")
    depth, _ = roll_panorama(load_depth(rec.depth_path, rec.depth_unit_m), 20.0)
    full, _ = scene_positions(depth, SliceConf(n=12), (rec.cam_x, rec.cam_y), rec.meters_per_pixel, s["heading"],
                              rec.tile_size)
    assert np.hypot(*(full - s["truth_xy"]).T).max() * rec.meters_per_pixel < 0.3  # m
