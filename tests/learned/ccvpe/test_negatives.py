"""The no-match target and the hard negatives of ``tiny-match`` against closed form: a marker
of a negative tile landing where the target says, the label "no location in this tile" exactly when the camera (or the target) is outside the net's tile,
the orientation bin of a known roll, and the extra bin's loss."""
import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from learned._small import fixed_batch, small_conf  # noqa: E402
from slicecli.learned.ccvpe.negatives import add_match_targets  # noqa: E402
from slicecli.learned.negatives import NegativeTile  # noqa: E402

ROOT = Path(__file__).resolve().parents[3] / "sample_data" / "vigor_synth"


def _sample(net, S=64, n=4, cam=(32.0, 32.0)):
    """A hand-made slice_samples dict: tiles of zeros, truth points inside the positive tile."""
    T = net.tile_size
    return {"angles": np.array([0.0, 90.0, 180.0, 270.0])[:n], "truth_xy": np.array([[20.0, 30.0]] * n),
            "tiles": np.zeros((n, T, T, 3), np.uint8), "shifts": np.zeros((n, 2), np.int64),
            "target": np.zeros((n, 2))}, np.asarray(cam)


def test_marker_of_a_negative_tile_lands_on_its_target_and_the_label_is_no_match(tmp_path):
    import cv2

    from slicecli.learned.ccvpe.negatives import to_output

    net = small_conf(out_size=32)  # out_size == tile_size: output px = net px
    S = 64
    # the negative tile lies 60 px east of the positive: the camera (32, 32) is at (-28, 32)
    # there, outside; the truth point (70, 30) at (10, 30), inside, where the marker is
    off = (-60.0, 0.0)  # camera px in the negative = camera px in the positive + off
    s, cam = _sample(net, S)
    s["truth_xy"] = np.array([[70.0, 30.0]] * 4)  # (70, 30) + off = (10, 30): inside the negative tile
    img = np.zeros((S, S, 3), np.uint8)
    cv2.circle(img, (10, 30), 3, (255, 255, 255), -1)
    path = tmp_path / "neg.png"
    cv2.imwrite(str(path), img)
    pool = [NegativeTile(str(path), off, "ring")]
    add_match_targets(s, cam, S, net, pool=pool, share=0.999999, shift_frac=0.25, rng=np.random.default_rng(1))
    assert s["negative"].all()
    for i in range(4):
        g = s["tiles"][i, ..., 0].astype(float)
        ys, xs = np.nonzero(g > 0.5 * g.max())
        w = g[ys, xs]
        centre = np.array([(xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()])
        # the disc is drawn about the pixel (10, 30): its image after rotation, resize and shift
        assert np.allclose(centre, s["target"][i], atol=0.75), f"slice {i}: marker at {centre}, target {s['target'][i]}"
    # the camera (-28, 32) lies outside the negative tile: no match, although the target is inside
    expect_cam = to_output(np.array([[32.0 - 60, 32.0]] * 4), s["angles"], s["shifts"], S, net.tile_size, 32)
    assert np.allclose(s["camera"], expect_cam)
    assert not s["match"].any(), "a tile without the camera must be labelled no-match"


def test_positive_matches_unless_its_target_or_camera_leaves_the_tile():
    net = small_conf(out_size=32)
    s, cam = _sample(net)
    s["target"] = np.array([[5.0, 5.0], [40.0, 5.0], [5.0, 5.0], [5.0, -1.0]])
    add_match_targets(s, cam, 64, net)
    assert s["match"].tolist() == [True, False, True, False] and not s["negative"].any()
    s, _ = _sample(net)
    s["target"] = np.array([[5.0, 5.0]] * 4)
    add_match_targets(s, (100.0, 32.0), 64, net)  # the camera outside the positive tile
    assert not s["match"].any()


def test_orientation_bin_of_a_known_roll():
    """Every slice of a panorama rolled by r looks along 90 + r in its rotated tile (the
    reference rotation aims it at 90 deg by the prior): bin round((90 + r) K / 360) mod K."""
    from slicecli.learned.ccvpe.data import slice_samples
    from slicecli.learned.records import records_from_split
    from slicecli.slicing import SliceConf

    rec = records_from_split(ROOT, "SynthA", "same_area_train")[0]
    net = small_conf()
    K = net.orientation_bins
    for r in (0.0, 45.0, -80.0):
        s = slice_samples(rec, SliceConf(n=4), net, rotation=r, supervision="camera")
        roll = 360.0 * round(r / 360.0 * 1024) / 1024  # whole columns of the 1024-px panorama
        assert np.allclose((s["azimuth"] - (90.0 + roll) + 180) % 360 - 180, 0.0, atol=1e-9)
        k = np.round(torch.from_numpy(s["azimuth"]) / (360.0 / K)).long() % K
        assert (k == round((90.0 + roll) * K / 360.0) % K).all()


def test_no_match_loss_is_the_extra_bins_cross_entropy():
    from slicecli.learned.ccvpe.model import CCVPENet, no_match_probability
    from slicecli.learned.ccvpe.train import CCVPETrainConf, compute_losses

    conf = small_conf(no_match=True)
    torch.manual_seed(0)
    net = CCVPENet(conf)
    slices, tiles, target, az = fixed_batch(conf)
    out = net(slices, tiles)
    match = torch.zeros(len(target), dtype=torch.bool)
    tc = CCVPETrainConf(w_nce=0.3, w_ori=0.7)
    total, terms = compute_losses(out, target, az, tc, conf, match)
    hm = out["heatmap"].reshape(len(target), -1)
    lse = torch.logsumexp(torch.cat([hm, out["no_match"][:, None]], 1), 1)
    expect = (lse - out["no_match"]).mean()  # -log p(no match), every sample; nothing else
    assert math.isclose(float(total.detach()), float(expect.detach()), rel_tol=1e-6)
    assert terms["nce"] == 0.0 and terms["ori"] == 0.0
    p = no_match_probability(out)
    assert torch.allclose(p, torch.exp(out["no_match"] - lse))
    # the fresh head starts near even odds against a flat heatmap (its bias: log H W)
    assert math.isclose(float(net.head_match[-1].bias.detach()), 2 * math.log(conf.out_size), rel_tol=1e-6)  # float32
