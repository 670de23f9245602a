"""Training the published architecture: the public targets and losses in closed form, and
`train slice --config slice-loc` end to end (checkpoint usable by --estimator slice-loc)."""

import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("efficientnet_pytorch")

from _helpers import run_cli  # noqa: E402
from slicecli.learned.sliceloc import data as D  # noqa: E402
from slicecli.learned.sliceloc import train as T  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[3] / "sample_data" / "vigor_synth"


def test_orientation_bins_public_layout():
    # 90 + 0: floor(90 / 22.5) = 4 -> bins 12 (all of it) and 11 (ratio 0)
    np.testing.assert_allclose(D.orientation_bins(90.0)[[12, 11]], [1.0, 0.0])
    w = D.orientation_bins(100.0)  # index 4, ratio 10 / 22.5
    assert w[12] == pytest.approx(1 - 10 / 22.5) and w[11] == pytest.approx(10 / 22.5) and w.sum() == pytest.approx(1)
    w = D.orientation_bins(10.0)  # index 0: bins 0 and 15
    assert w[0] == pytest.approx(1 - 10 / 22.5) and w[15] == pytest.approx(10 / 22.5)
    assert D.wrap_orientation(90 - 135.0) == 315.0 and D.wrap_orientation(90 + 300.0) == 30.0


def test_location_target_and_rotation():
    g = D.location_target((40.0, -20.0), crop=640.0, sigma=4.0)
    r, c = np.unravel_index(g.argmax(), g.shape)
    # o = int(-d 512/640): (-32, 16); the grid is linspace(-256 + o, 256 + o, 512) -> zero near 256 - o
    # the peak sits within a pixel of that zero: > exp(-(0.5^2 + 0.5^2) / (2 * 4^2))
    assert (c, r) == (round((256 + 32) * 511 / 512), round((256 - 16) * 511 / 512)) and g.max() > math.exp(-0.5 / 32)
    # the public rotate_point turns counter-clockwise on screen: east (+x) goes to north (-y) at 90 deg
    np.testing.assert_allclose(D.public_rotate([330.0, 320.0], 320.0, 90.0), [320.0, 310.0], atol=1e-12)


def test_losses_closed_form():
    # InfoNCE with one positive of weight 1: -log softmax at that cell
    s = torch.tensor([[0.5, -0.2, 0.1]])
    lab = torch.tensor([[0.0, 1.0, 0.005]])  # 0.005 < 1e-2: not a positive
    want = -torch.log_softmax(s / 0.1, dim=1)[0, 1]
    assert float(T.info_nce(s, lab, 0.1)) == pytest.approx(float(want), rel=1e-6)
    # the orientation term is the Gaussian-weighted squared (cos, sin) error per batch
    conf = T.SliceLocTrainConf()
    B, size = 2, 512
    logits = torch.zeros(B, size * size)
    gauss = torch.zeros(B, 1, size, size)
    gauss[:, 0, 100, 200] = 1.0
    ori = torch.zeros(B, 2, size, size)
    ori[:, 0] = 1.0  # the field says 0 deg everywhere
    target = torch.tensor([[0.0, 1.0]] * B)  # 90 deg: squared error (1-0)^2 + (0-1)^2 = 2
    scores = [torch.zeros(B, 16, k, k) for k in (8, 16, 32, 64, 128, 256)]
    bins = torch.zeros(B, 16)
    bins[:, 12] = 1.0
    total, terms = T.losses((logits, None, ori, *scores), gauss, bins, target, conf)
    assert terms["ori"] == pytest.approx(2.0)
    assert terms["ce"] == pytest.approx(math.log(size * size), rel=1e-6)  # a uniform heatmap
    # uniform scores: each level's InfoNCE is log(16 h w)
    want_nce = np.mean([math.log(16 * k * k) for k in (8, 16, 32, 64, 128, 256)])
    assert terms["nce"] == pytest.approx(want_nce, rel=1e-5)
    assert float(total) == pytest.approx(terms["ce"] + 1e4 * terms["nce"] + 10 * terms["ori"], rel=1e-6)


def test_conf_checks():
    from slicecli.errors import SlicecliError

    with pytest.raises(SlicecliError, match="even number"):
        T.SliceLocTrainConf(slices=5)
    with pytest.raises(SlicecliError, match="unknown slice-loc train setting"):
        T.SliceLocTrainConf.from_dict({"lrr": 1})


def test_train_cli_then_localize_with_the_checkpoint(tmp_path, capsys):
    """One step from a known start (--init): the loss terms are finite and every weight moved
    (Adam moves each parameter with a non-zero gradient by about lr; a step that is skipped, or
    an optimiser over the wrong parameters, leaves them equal) but the four the forward never
    uses; then the checkpoint localizes."""
    from slicecli.learned.sliceloc.model import SliceLocNet

    torch.manual_seed(0)
    start = SliceLocNet()
    init = tmp_path / "init.pt"
    torch.save(start.state_dict(), init)
    w = tmp_path / "w.pt"
    args = ["train", "slice", "--root", SAMPLE, "--city", "SynthA", "--config", "slice-loc", "--set", "limit=1",
            "--set", "slices=4", "--set", "val_limit=1", "--epochs", 1, "--no-progress", "--init", init, "--out", w]
    code, _, err = run_cli(capsys, *args)
    assert code == 0, err
    assert "val median slice error" in err and "wrote" in err
    ckpt = torch.load(w, weights_only=True)
    assert ckpt["config"]["model"]["name"] == "slice-loc" and ckpt["epoch"] == 0
    train = ckpt["metrics"]["train"]
    assert ckpt["metrics"]["steps"] == 1 and all(math.isfinite(train[k]) for k in ("loss", "ce", "nce", "ori"))
    sd = ckpt["state_dict"]
    names = [n for n, _ in start.named_parameters()]
    assert all(torch.isfinite(sd[n]).all() for n in names)
    unchanged = [n for n, p in start.named_parameters() if torch.equal(sd[n], p.detach())]
    # the EfficientNets' classifier heads are part of the public layout but not of its forward
    assert unchanged == [f"{v}_efficientnet._fc.{k}" for v in ("grd", "sat") for k in ("weight", "bias")]
    # the trained checkpoint is a Slice-Loc checkpoint: --init and --estimator slice-loc take it
    code, _, err = run_cli(capsys, "localize", "--root", SAMPLE, "--city", "SynthA", "--estimator", "slice-loc",
                           "--estimator-set", f"weights={w}", "--slices", 4, "--limit", 1, "--no-progress",
                           "--out", tmp_path / "LOC.csv")
    assert code == 0, err
    code, _, err = run_cli(capsys, "train", "slice", "--root", SAMPLE, "--city", "SynthA", "--config", "tiny",
                           "--init", w, "--epochs", 1, "--out", tmp_path / "t.pt")
    assert code != 0 and "--init is for --config slice-loc" in err


# --- the samples the trainer builds -----------------------------------------------------------
def _marker_record(tmp_path, heading=30.0, cam=(460.0, 350.0), S=800, W=720):
    """A panorama W px wide (0.5 deg per column at 720: every roll below is a whole column) and an
    S px tile, black but for a 5 x 5 white marker centred on the camera pixel."""
    import cv2

    from slicecli.learned.records import PanoRecord

    pano = np.random.default_rng(1).integers(0, 255, (W // 2, W, 3), dtype=np.uint8)
    tile = np.zeros((S, S, 3), np.uint8)
    cx, cy = int(cam[0]), int(cam[1])
    tile[cy - 2:cy + 3, cx - 2:cx + 3] = 255
    cv2.imwrite(str(tmp_path / "p.png"), pano)
    cv2.imwrite(str(tmp_path / "t.png"), tile)
    return PanoRecord("q", str(tmp_path / "p.png"), str(tmp_path / "t.png"), None, cam[0], cam[1], S, 0.3,
                      heading, 1.0, "C")


def _expected_bins(roll):
    """Closed form of the public orientation target for a roll r: the angle a = 90 + r (deg, in
    [0, 360)) lies a fraction f = a / 22.5 - k past bin boundary k = floor(a / 22.5); the public
    layout counts bins backwards (bin 16 - k, mod 16, takes 1 - f, the next one down f)."""
    a = (90.0 + roll) % 360.0
    k = math.floor(a / 22.5)
    f = a / 22.5 - k
    w = np.zeros(16)
    w[(16 - k) % 16] += 1.0 - f
    w[(15 - k) % 16] += f
    return w, a


@pytest.mark.parametrize("rotation, seed", [(30.0, 0), (-45.0, 1), (-100.0, 2)])
def test_samples_put_the_target_on_the_marker_and_bin_the_roll(tmp_path, rotation, seed):
    """Camera supervision: the marker painted at the camera pixel of the tile must sit, in every
    slice's network tile (shifted, turned, cropped 640 of 800 px, resized to 512), under the
    Gaussian target's peak. Bound 3.5 px of the 512 frame: the target grid's integer offset
    (< 1 px) and linspace spacing 512/511 (< 0.5 px), the public rotate_point turning about tile
    px S/2 while PIL turns about the continuous centre (0.5 sqrt 2 raw px off: <= 1.41 raw =
    1.13 net px under a turn), the bilinear resize's half-pixel alignment (0.125 raw px) and the
    nearest-neighbour turn of the marker (<= 0.5 px): 3.3 px."""
    rec = _marker_record(tmp_path)
    conf = T.SliceLocTrainConf(supervision="camera", slices=4)
    s = D.sliceloc_samples(rec, conf, rotation=rotation, rng=np.random.default_rng(seed))
    assert s["tiles"].shape == (4, 512, 512, 3) and s["gauss"].shape == (4, 512, 512)  # every slice kept
    for i in range(4):
        w = s["tiles"][i, ..., 0].astype(float)
        ys, xs = np.nonzero(w > 0)
        assert xs.size > 0, i  # the marker is in the frame
        marker = np.array([(xs * w[ys, xs]).sum(), (ys * w[ys, xs]).sum()]) / w[ys, xs].sum()
        r, c = np.unravel_index(s["gauss"][i].argmax(), (512, 512))
        assert np.hypot(c - marker[0], r - marker[1]) < 3.5, (i, (c, r), marker)
        assert s["gauss"][i].max() > math.exp(-0.5 / 32)  # a peak on the grid, not a tail
    want, a = _expected_bins(rotation)
    np.testing.assert_allclose(s["bins"], np.tile(want, (4, 1)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(s["ori"], np.tile([math.cos(math.radians(a)), math.sin(math.radians(a))], (4, 1)),
                               rtol=0, atol=1e-12)


def test_expected_bins_by_hand():
    # the closed form above on three rolls worked out by hand: 90 + 30 = 120 = 5 * 22.5 + 7.5
    # -> bins 11 (2/3) and 10 (1/3); 90 - 45 = 45 -> bin 14 whole; 90 - 100 = -10 = 350 = 15 *
    # 22.5 + 12.5 -> bins 1 (4/9) and 0 (5/9)
    for roll, want in ((30.0, {11: 2 / 3, 10: 1 / 3}), (-45.0, {14: 1.0}), (-100.0, {1: 4 / 9, 0: 5 / 9})):
        w, _ = _expected_bins(roll)
        full = np.zeros(16)
        for k, v in want.items():
            full[k] = v
        np.testing.assert_allclose(w, full, atol=1e-12)


def test_loss_shares_of_two_ranks_sum_to_the_batch_loss():
    """Data-parallel Slice-Loc: each rank's loss over the step's normalisers summed over the ranks
    (slices, and each level's positive label weights) is its share; the shares of an uneven split
    (2 + 1 slices) add up to the one-process loss of the 3 slices, value and gradient (float32
    sums of at most 512 * 512 terms per slice regrouped: within 2 x 3 slices x 512^2 x eps of the
    terms' magnitude); ranks normalising by their own counts would not."""
    g = torch.Generator().manual_seed(0)
    B, size = 3, 512
    gauss = torch.from_numpy(np.stack([D.location_target((dx, dy), 640.0) for dx, dy in
                                       ((0, 0), (40, -20), (-100, 60))]))[:, None]
    bins = torch.from_numpy(np.stack([D.orientation_bins(a) for a in (90.0, 100.0, 10.0)])).float()
    ori_t = torch.nn.functional.normalize(torch.randn(B, 2, generator=g), dim=1)
    levels = [size // k for k in (64, 32, 16, 8, 4, 2)]
    raw = [torch.randn(B, size * size, generator=g), torch.zeros(B, 1, size, size),
           torch.nn.functional.normalize(torch.randn(B, 2, size, size, generator=g), dim=1),
           *(torch.rand(B, 16, h, h, generator=g) * 2 - 1 for h in levels)]
    conf = T.SliceLocTrainConf()

    def loss_of(rows, den=None):
        out = [t[rows].clone().requires_grad_(True) for t in raw]
        loss, _ = T.losses(out, gauss[rows], bins[rows], ori_t[rows], conf, den)
        loss.backward()
        return float(loss.detach()), out

    whole, out = loss_of(slice(0, 3))
    parts = [slice(0, 2), slice(2, 3)]
    dens = [T.loss_normalisers([raw[0][p], None, None, *raw[3:]], T.level_labels([None, None, None, *(t[p] for t in raw[3:])],
                                                                                   gauss[p], bins[p])) for p in parts]
    den = dens[0] + dens[1]
    shares = [loss_of(p, den) for p in parts]
    scale = 2 * B * size * size * float(torch.finfo(torch.float32).eps)
    assert abs(sum(s for s, _ in shares) - whole) <= scale * abs(whole), (whole, [s for s, _ in shares])
    for k in (0, 2, 3, 8):  # logits, orientation, the coarsest and the finest level
        joined = torch.cat([o[k].grad for _, o in shares])
        assert torch.allclose(joined, out[k].grad, rtol=0, atol=scale * float(out[k].grad.abs().max())), k
    own = sum(loss_of(p)[0] for p in parts)  # each rank normalising by itself: not the batch loss
    assert abs(own - whole) > 0.1 * abs(whole), (own, whole)
    print(f"own-normalised / batch loss: {own / whole:.3f}")
