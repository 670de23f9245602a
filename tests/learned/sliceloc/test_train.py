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
    w = tmp_path / "w.pt"
    args = ["train", "slice", "--root", SAMPLE, "--city", "SynthA", "--config", "slice-loc", "--set", "limit=1",
            "--set", "slices=4", "--set", "val_limit=1", "--epochs", 1, "--no-progress", "--out", w]
    code, _, err = run_cli(capsys, *args)
    assert code == 0, err
    assert "val median slice error" in err and "wrote" in err
    ckpt = torch.load(w, weights_only=True)
    assert ckpt["config"]["model"]["name"] == "slice-loc" and ckpt["epoch"] == 0
    assert ckpt["metrics"]["steps"] == 1 and math.isfinite(ckpt["metrics"]["train"]["loss"])
    # the trained checkpoint is a Slice-Loc checkpoint: --init and --estimator slice-loc take it
    code, _, err = run_cli(capsys, "localize", "--root", SAMPLE, "--city", "SynthA", "--estimator", "slice-loc",
                           "--estimator-set", f"weights={w}", "--slices", 4, "--limit", 1, "--no-progress",
                           "--out", tmp_path / "LOC.csv")
    assert code == 0, err
    code, _, err = run_cli(capsys, "train", "slice", "--root", SAMPLE, "--city", "SynthA", "--config", "tiny",
                           "--init", w, "--epochs", 1, "--out", tmp_path / "t.pt")
    assert code != 0 and "--init is for --config slice-loc" in err
