"""The ccvpe estimator's frames: a stub net whose heatmap peak sits at a known pixel of the
rotated frame must come back as the right pixel of the original tile, with the right heading."""
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from learned._small import small_conf  # noqa: E402
from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.estimators import PairInput, get_estimator  # noqa: E402
from slicecli.learned.ccvpe.estimator import CCVPEEstimator  # noqa: E402
from slicecli.slicing import SliceConf  # noqa: E402


class PeakNet(torch.nn.Module):
    """Heatmap peak at output pixel (col, row) = peak for every input; orientation az deg."""

    def __init__(self, conf, peak, az):
        super().__init__()
        self.conf, self.peak, self.az = conf, peak, az
        self.calls = []

    def forward(self, slices, tiles):
        self.calls.append((tuple(slices.shape), tuple(tiles.shape)))
        B, O = slices.shape[0], self.conf.out_size
        hm = torch.zeros(B, O, O)
        hm[:, self.peak[1], self.peak[0]] = 10.0
        a = math.radians(self.az)
        ori = torch.tensor([math.cos(a), math.sin(a)]).view(1, 2, 1, 1).expand(B, 2, O, O)
        return {"heatmap": hm, "orientation": ori}


def _item(S=128, n=4, prior=0.0):
    pano = np.random.default_rng(0).integers(0, 255, (64, 128, 3), dtype=np.uint8)
    tile = np.zeros((S, S, 3), np.uint8)
    return PairInput("q", "t", pano, tile, 0.5, 2.5, prior, 50.0, SliceConf(n=n))


def test_peak_in_the_rotated_frame_is_restored_to_the_tile():
    # S = 128 tile, 64 px output: output pixel (48, 32) is rotated-tile px (96.5, 64.5),
    # i.e. (32.5, 0.5) from the centre (64, 64), "ahead" (east) of the camera in the rotated frame.
    conf = small_conf(out_size=64)
    net = PeakNet(conf, (48, 32), 100.0)
    est = CCVPEEstimator.from_model(net)
    poses, ss = est.run(_item(), single_shot=True)
    assert ss is None
    assert net.calls == [((4, 3, 16, 16), (4, 3, 32, 32))]  # the n slices in one pass
    # slice i looks along 360 i / 4 = N, E, S, W: "ahead" is that direction in the original tile
    expect = np.array([[64.5, 31.5], [96.5, 64.5], [63.5, 96.5], [31.5, 63.5]])
    assert np.allclose(poses.xy, expect, atol=1e-9)
    # the field says 100 deg in the rotated frame (slices look at 90 there): camera heading 10
    assert np.allclose(poses.heading, 10.0, atol=1e-4)
    assert np.allclose(poses.score, 1.0 / (1.0 + (64 * 64 - 1) * math.exp(-10)), rtol=1e-5)


def test_prior_heading_rotates_the_frame_too():
    conf = small_conf(out_size=64)
    est = CCVPEEstimator.from_model(PeakNet(conf, (48, 32), 90.0))
    poses, _ = est.run(_item(n=4, prior=90.0))
    # prior 90: slice 0 looks east, 1 south, ...
    assert np.allclose(poses.xy[0], [96.5, 64.5]) and np.allclose(poses.xy[1], [63.5, 96.5])
    assert np.allclose(poses.heading, 90.0, atol=1e-4)


def test_batches_pairs_in_one_pass():
    conf = small_conf(out_size=64)
    net = PeakNet(conf, (48, 32), 90.0)
    est = CCVPEEstimator.from_model(net)
    res = est.run_batch([_item(n=4), _item(n=6)])
    assert [len(r.xy) for r in res] == [4, 6] and len(net.calls) == 1
    assert np.allclose(res[1].xy[0], [64.5, 31.5])


def test_registry_settings_and_errors(tmp_path):
    with pytest.raises(SlicecliError, match="needs --estimator-set weights"):
        get_estimator("ccvpe", {})
    with pytest.raises(SlicecliError, match="unknown ccvpe estimator setting.*wieghts"):
        get_estimator("ccvpe", {"wieghts": "x"})
    with pytest.raises(SlicecliError, match="checkpoint not found"):
        get_estimator("ccvpe", {"weights": str(tmp_path / "none.pt")})


def test_run_many_equals_one_pair_at_a_time_in_float64():
    """Several pairs in one forward pass (the default on a GPU) = each pair alone, in the items'
    order, with a real (small, seeded) CCVPENet in float64: every array of every pair. The batch
    size changes only how some kernels block their sums (measured: a score 2 ulp apart), so
    the fields agree to float64 rounding compounded over the net (sums of a few hundred terms
    in the convolutions, 1,024 in the softmax, ~20 layers: ~1e-11 relative); 1e-9 bounds it. The heatmap argmax is then the same
    cell (a flip would need two logits within that of each other), so the points are exact."""
    from slicecli.learned.ccvpe.model import CCVPENet

    torch.manual_seed(0)
    est = CCVPEEstimator.from_model(CCVPENet(small_conf()).double().eval())
    rng = np.random.default_rng(3)
    items = [PairInput(f"q{k}", f"t{k}", rng.integers(0, 255, (64, 128, 3), dtype=np.uint8),
                       rng.integers(0, 255, (S, S, 3), dtype=np.uint8), 0.5, 2.5, prior, 50.0, SliceConf(n=n))
             for k, (n, prior, S) in enumerate(((4, 0.0, 128), (6, 30.0, 96), (4, -50.0, 128)))]
    many = est.run_many(items)
    one = [est.run(it) for it in items]
    assert len(many) == 3
    for k, ((a, _), (b, _)) in enumerate(zip(many, one)):
        assert a.xy.shape == (items[k].slicing.n, 2)
        np.testing.assert_array_equal(a.xy, b.xy, err_msg=str(k))
        np.testing.assert_array_equal(a.extra["rotated_xy"], b.extra["rotated_xy"], err_msg=str(k))
        np.testing.assert_array_equal(a.extra["angles"], b.extra["angles"], err_msg=str(k))
        np.testing.assert_allclose(a.heading, b.heading, rtol=0, atol=1e-9 * 360, err_msg=str(k))
        np.testing.assert_allclose(a.score, b.score, rtol=1e-9, atol=0, err_msg=str(k))
    assert not np.allclose(one[0][0].score, one[2][0].score)  # different pairs: a swap would show


class NoMatchNet(PeakNet):
    """PeakNet with a no-match logit per slice: ``nm[i % len(nm)]``."""

    def __init__(self, conf, peak, az, nm):
        super().__init__(conf, peak, az)
        self.nm = nm

    def forward(self, slices, tiles):
        out = super().forward(slices, tiles)
        B = slices.shape[0]
        out["no_match"] = torch.tensor([self.nm[i % len(self.nm)] for i in range(B)], dtype=torch.float32)
        return out


def test_no_match_slices_get_null_points_and_the_rest_the_net():
    """A slice whose no-match bin wins (p >= 0.5) gets a scene point drawn uniformly in the tile
    by the pair's seeded RNG (a draw from the background); the others keep the restored argmax;
    the score is 1 - p in closed form; ``no_match=keep`` keeps every argmax."""
    from slicecli.learned.ccvpe.estimator import null_points

    conf = small_conf(out_size=64, no_match=True)
    nm = [20.0, -20.0, 20.0, -20.0]
    est = CCVPEEstimator.from_model(NoMatchNet(conf, (48, 32), 100.0, nm))
    poses, _ = est.run(_item())
    restored = np.array([[64.5, 31.5], [96.5, 64.5], [63.5, 96.5], [31.5, 63.5]])
    drawn = null_points("q", "t", 4, 128)
    assert (drawn >= 0).all() and (drawn < 128).all() and not np.allclose(drawn, null_points("q", "t2", 4, 128))
    assert np.allclose(poses.xy[[1, 3]], restored[[1, 3]]), "matching slices must keep the net's point"
    assert np.array_equal(poses.xy[[0, 2]], drawn[[0, 2]]), "no-match slices must get the pair's null draw"
    lse = np.log(64 * 64 - 1 + math.exp(10.0) + np.exp(np.array(nm)))
    assert np.allclose(poses.score, 1.0 - np.exp(np.array(nm) - lse), atol=1e-6)
    assert poses.extra["no_match"].tolist() == [True, False, True, False]
    est.no_match = "keep"
    assert np.allclose(est.run(_item())[0].xy, restored)


@pytest.mark.slow  # the exports and onnx's imports: ~5-25 s here
def test_mode_onnx_equals_eager_on_the_shipped_nets(tmp_path):
    """mode=onnx (the forward exported to ONNX once per checkpoint, run by ONNX Runtime) on the
    shipped tiny-match slice net and the tiny whole-panorama net: the same argmax cells (points
    exact), and headings, scores and no-match probabilities within float32 rounding of this
    net (sums of <= ~600 terms over ~20 layers: <= ~1e-4 relative; 1e-4 rad of heading). A
    dropped output, a frozen batch size or another net's graph would be O(1) off or fail. The
    exports are cached by weights digest: a second estimator exports nothing."""
    pytest.importorskip("onnxruntime", reason="onnxruntime not installed (pip install 'slicecli[onnx]')")
    from pathlib import Path

    models = Path(__file__).resolve().parents[3] / "sample_data" / "models"
    conf = {"weights": str(models / "slice_match.pt"), "single_weights": str(models / "pano_tiny.pt"),
            "device": "cpu", "no_match": "keep", "export_dir": str(tmp_path)}
    eager = get_estimator("ccvpe", conf)
    onnx = get_estimator("ccvpe", {**conf, "mode": "onnx"})
    exports = sorted(tmp_path.glob("*.onnx"))
    assert len(exports) == 2
    rng = np.random.default_rng(5)
    items = [PairInput(f"q{k}", f"t{k}", rng.integers(0, 255, (64, 128, 3), dtype=np.uint8),
                       rng.integers(0, 255, (S, S, 3), dtype=np.uint8), 0.5, 2.5, prior, 50.0, SliceConf(n=n))
             for k, (n, prior, S) in enumerate(((4, 0.0, 128), (6, 30.0, 96), (3, 10.0, 128)))]
    for (a, sa), (b, sb) in zip(eager.run_many(items), onnx.run_many(items)):
        np.testing.assert_array_equal(b.extra["rotated_xy"], a.extra["rotated_xy"])
        np.testing.assert_allclose(b.xy, a.xy, rtol=0, atol=1e-9)
        dh = (b.heading - a.heading + 180.0) % 360.0 - 180.0
        np.testing.assert_allclose(dh, 0.0, atol=np.degrees(1e-4))
        np.testing.assert_allclose(b.score, a.score, rtol=1e-4)
        np.testing.assert_allclose(b.extra["p_no_match"], a.extra["p_no_match"], rtol=1e-4, atol=1e-7)
        assert (sb.x, sb.y) == pytest.approx((sa.x, sa.y), abs=1e-9)
        assert abs((sb.heading - sa.heading + 180.0) % 360.0 - 180.0) < np.degrees(1e-4)
    stamps = [p.stat().st_mtime_ns for p in exports]
    get_estimator("ccvpe", {**conf, "mode": "onnx"})
    assert [p.stat().st_mtime_ns for p in sorted(tmp_path.glob("*.onnx"))] == stamps
    with pytest.raises(SlicecliError, match="mode=onnx runs on the CPU in float32"):
        get_estimator("ccvpe", {**conf, "mode": "onnx", "precision": "float64"})
