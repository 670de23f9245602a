"""The whole-panorama network (the single-shot learned baseline, CCVPE proper): shapes and
gradients, the training sample's frame, the estimator's single-shot pose, batching."""
import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from learned._small import SMALL, fixed_batch, small_conf  # noqa: E402
from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.estimators import PairInput  # noqa: E402
from slicecli.learned.ccvpe import model as M  # noqa: E402
from slicecli.learned.ccvpe import train as T  # noqa: E402
from slicecli.learned.ccvpe.data import panorama_sample, to_net  # noqa: E402
from slicecli.learned.ccvpe.estimator import CCVPEEstimator  # noqa: E402
from slicecli.learned.trainer import set_deterministic  # noqa: E402
from slicecli.slicing import SliceConf, restore_points  # noqa: E402

ROOT = Path(__file__).resolve().parents[3] / "sample_data" / "vigor_synth"


def pano_conf(**kw):
    return small_conf(**{"ground": "panorama", "ground_cols": 4, **kw})


def test_panorama_net_shapes_and_every_parameter_gets_a_gradient():
    conf = pano_conf()
    net = M.CCVPENet(conf)
    g = torch.Generator().manual_seed(0)
    ground = torch.randn(3, 3, conf.slice_size, 2 * conf.slice_size, generator=g)
    tiles = torch.randn(3, 3, conf.tile_size, conf.tile_size, generator=g)
    out = net(ground, tiles)
    assert out["heatmap"].shape == (3, conf.out_size, conf.out_size)
    assert out["orientation"].shape == (3, 2, conf.out_size, conf.out_size)
    # the descriptor keeps ground_cols azimuth sectors: its projection sees C * 4 inputs
    assert net.slice_proj[0].in_features == 4 * net.slice_encoder.channels[conf.levels[0]]
    (out["heatmap"].square().mean() + out["orientation"].square().mean()
     + sum(m.square().mean() for m in out["matching"])).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters())


def test_sector_descriptor_sees_which_way_the_view_looks():
    # a quarter turn of the panorama rolls its feature columns by a quarter: a globally pooled
    # descriptor cannot tell (exactly the same), a 4-sector one does
    torch.manual_seed(0)
    C = 16  # channels of level 3 (SMALL widths)
    f = torch.randn(2, C, 2, 8)
    rolled = torch.roll(f, shifts=2, dims=-1)
    for cols in (1, 4):
        net = M.CCVPENet(pano_conf(ground_cols=cols)).eval()
        with torch.no_grad():
            d = float((net.ground_descriptor(f, 2) - net.ground_descriptor(rolled, 2)).norm())
        assert (d < 1e-6) if cols == 1 else (d > 0.1), (cols, d)


def test_bad_ground_settings():
    with pytest.raises(SlicecliError, match="ground must be slice or panorama"):
        small_conf(ground="cube")
    with pytest.raises(SlicecliError, match="ground_cols must be >= 1"):
        small_conf(ground_cols=0)
    assert M.make_conf("tiny-pano").ground == "panorama"


def test_one_training_step_lowers_the_panorama_loss():
    conf = pano_conf()
    set_deterministic(0)
    net = M.CCVPENet(conf)
    tc = T.CCVPETrainConf(lr=1e-3, supervision="camera")
    opt = T.make_optimizer(net, tc)
    _, tiles, target, az = fixed_batch(conf, B=4)
    ground = torch.randn(4, 3, conf.slice_size, 2 * conf.slice_size, generator=torch.Generator().manual_seed(1))
    batch = (ground, tiles, target, az)

    def loss_now():
        with torch.no_grad():
            return float(T.compute_losses(net(ground, tiles), target, az, tc, conf)[0])

    before = loss_now()
    T.train_step(net, opt, batch, tc)
    assert loss_now() < before


def _record(query=0):
    from slicecli.learned.records import records_from_split

    return records_from_split(ROOT, "SynthA", "same_area_train")[query]


def test_panorama_sample_target_is_the_camera_in_the_rotated_frame():
    rec = _record()
    conf = pano_conf(out_size=64)
    s = panorama_sample(rec, conf, rotation=30.0)
    assert s["slices"].shape == (1, conf.slice_size, 2 * conf.slice_size, 3)
    assert s["tiles"].shape == (1, conf.tile_size, conf.tile_size, 3)
    # back from output px to the original tile: the camera pixel of the split
    back = to_net(to_net(s["target"], conf.out_size, conf.tile_size), conf.tile_size, rec.tile_size)
    # (to_net(a, src, dst) with src/dst swapped is from_net)
    cam = restore_points(back[0], s["angles"][0], rec.tile_size)
    assert np.allclose(cam, [rec.cam_x, rec.cam_y], atol=1e-9)
    # the roll moved the heading by the rotation (rounded to whole columns); the rotated frame
    # adds the reference rotation, which brings the prior centre direction to east (90)
    assert math.isclose(s["angles"][0], (90.0 - rec.heading) % 360.0)
    W = 2 * 512  # the sample's panoramas are 1024 px wide
    expect = (rec.heading + 360.0 * round(30.0 / 360.0 * W) / W + s["angles"][0]) % 360.0
    assert math.isclose(float(s["azimuth"][0]), expect, abs_tol=1e-9)


def test_panorama_training_needs_camera_supervision(tmp_path):
    with pytest.raises(SlicecliError, match="supervision camera"):
        T.main(ROOT, ["SynthA"], "same_area_train", "none", tmp_path / "w.pt", config="tiny",
               sets={**SMALL, "ground": "panorama", "epochs": 1, "limit": 1}, progress=False)


class PeakNet(torch.nn.Module):
    """Heatmap peak at a fixed output pixel and a fixed orientation, for every input."""

    def __init__(self, conf, peak, az):
        super().__init__()
        self.conf, self.peak, self.az, self.calls = conf, peak, az, []

    def forward(self, ground, tiles):
        self.calls.append(tuple(ground.shape))
        B, O = ground.shape[0], self.conf.out_size
        hm = torch.zeros(B, O, O)
        hm[:, self.peak[1], self.peak[0]] = 10.0
        a = math.radians(self.az)
        return {"heatmap": hm, "orientation": torch.tensor([math.cos(a), math.sin(a)]).view(1, 2, 1, 1).expand(B, 2, O, O)}


def _item(prior=0.0, S=128):
    pano = np.random.default_rng(0).integers(0, 255, (64, 128, 3), dtype=np.uint8)
    return PairInput("q", "t", pano, np.zeros((S, S, 3), np.uint8), 0.5, 2.5, prior, 50.0, SliceConf(n=4))


def test_single_shot_pose_is_restored_from_the_rotated_frame():
    # prior 0: the tile is turned 90 deg clockwise so the panorama's centre looks east.
    # Output px (48, 32) of 64 = rotated-tile px (96.5, 64.5): 32.5 px east of the centre,
    # i.e. 32.5 px north of it in the original tile; 100 deg in the rotated frame = heading 10.
    slice_net = PeakNet(small_conf(out_size=64), (32, 32), 90.0)
    single = PeakNet(pano_conf(out_size=64), (48, 32), 100.0)
    est = CCVPEEstimator.from_model(slice_net, single=single)
    res = est.run_many([_item(), _item(prior=90.0)], single_shot=True)
    assert single.calls == [(2, 3, 16, 32)] and len(slice_net.calls) == 1  # one pass for both pairs
    ss0, ss1 = res[0][1], res[1][1]
    assert np.allclose([ss0.x, ss0.y], [64.5, 31.5]) and math.isclose(ss0.heading, 10.0, abs_tol=1e-4)
    # prior 90: no rotation, "east of the centre" stays east; heading 100
    assert np.allclose([ss1.x, ss1.y], [96.5, 64.5]) and math.isclose(ss1.heading, 100.0, abs_tol=1e-4)
    assert 0 < ss0.score <= 1
    assert est.run(_item(), single_shot=False)[1] is None


def test_weights_of_the_wrong_kind_are_refused(tmp_path):
    from slicecli.learned.checkpoint import save_checkpoint

    pano_w, slice_w = tmp_path / "pano.pt", tmp_path / "slice.pt"
    for path, conf in ((pano_w, pano_conf()), (slice_w, small_conf())):
        save_checkpoint(path, M.CCVPENet(conf), config={"model": conf.to_dict()}, epoch=0)
    with pytest.raises(SlicecliError, match="whole-panorama network.*single_weights") as e:
        CCVPEEstimator({"weights": str(pano_w)})
    assert str(pano_w) in str(e.value)
    with pytest.raises(SlicecliError, match="must be a whole-panorama network"):
        CCVPEEstimator({"weights": str(slice_w), "single_weights": str(slice_w)})
    est = CCVPEEstimator({"weights": str(slice_w), "single_weights": str(pano_w), "device": "cpu"})
    assert est.single.conf.ground == "panorama"
