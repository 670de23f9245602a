"""slice-loc grouped by query (``SliceLocEstimator.run_many``, mode fast): a query's slices are
cut and ground-encoded once for all its candidate tiles, the rest runs ``pass_pairs`` candidates
per forward. On a stand-in with SliceLocNet's split contract (``encode_ground``,
``locate_encoded``; per-sample float64 kernels, every output depending on both views), two
queries x three tiles (one tile shared) handed over interleaved must give, for any pass size,
the numbers of each pair alone through the public forward and read-out (mode eager), exactly:
a mis-paired tile, a repeated descriptor of another query or a shifted slice range would show."""

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

SAMPLE = Path(__file__).resolve().parents[3] / "sample_data" / "vigor_synth"


class SplitNet(torch.nn.Module):
    """encode_ground: two descriptors per slice; locate_encoded: a 1 x 1 conv of the tile plus
    both descriptors; forward: the same as whole fields (the eager path's contract)."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(3)
        self.conv = torch.nn.Conv2d(3, 3, 1).double()
        self.m = torch.nn.Parameter(torch.randn(3, 3, dtype=torch.float64))
        self.ground_calls = []

    def encode_ground(self, grd):
        self.ground_calls.append(grd.shape[0])
        return [grd.mean(dim=(2, 3)), grd[:, :, ::128, ::128].flatten(1)]

    def _fields(self, g, sat):
        y = self.conv(sat) + (g[0] @ self.m)[:, :, None, None] + g[1].sum(dim=1)[:, None, None, None]
        logits = y[:, 0].flatten(1)
        heat = torch.softmax(logits, dim=-1).reshape(y.shape[0], 1, *y.shape[2:])
        return logits, heat, torch.nn.functional.normalize(y[:, 1:3], p=2, dim=1)

    def forward(self, grd, sat):
        self.ground_calls.append(grd.shape[0])
        return self._fields([grd.mean(dim=(2, 3)), grd[:, :, ::128, ::128].flatten(1)], sat)

    def locate_encoded(self, g, sat):
        _, heat, ori = self._fields(g, sat)
        B, _, H, W = heat.shape
        flat = heat.reshape(B, -1).argmax(dim=1)
        rows, cols = flat // W, flat % W
        return heat, rows, cols, ori[torch.arange(B), :, rows, cols]


def items():
    import cv2

    from slicecli.estimators import PairInput
    from slicecli.slicing import SliceConf

    panos = sorted((SAMPLE / "SynthA" / "panorama").glob("*.jpg"))[:2]
    tiles = [cv2.imread(str(t)) for t in sorted((SAMPLE / "SynthA" / "satellite").glob("*.png"))[:4]]
    cand = [[0, 1, 2], [0, 3, 2]]
    return [PairInput(f"q{j}", f"t{t}", cv2.imread(str(p)), tiles[t], 0.275, 2.5, 30.0 * j, 50.0, SliceConf(n=4))
            for r in range(3) for j, p in enumerate(panos) for t in [cand[j][r]]]


def test_grouped_fast_path_equals_each_pair_through_the_forward():
    from slicecli.learned.sliceloc.estimator import SliceLocEstimator

    pairs = items()
    net = SplitNet()
    eager = SliceLocEstimator.from_net(net, mode="eager")
    want = [eager.run(it) for it in pairs]
    assert net.ground_calls == [4] * 6  # the forward encodes each pair's slices
    for pass_pairs in (1, 2, 5):
        net.ground_calls.clear()
        est = SliceLocEstimator.from_net(net, mode="eager")
        est.mode, est.runner, est.pass_pairs = "fast", net, pass_pairs
        got = est.run_many(pairs)
        assert net.ground_calls == [4, 4]  # once per query
        for k, ((a, _), (b, _)) in enumerate(zip(got, want)):
            for key in ("xy", "heading", "score"):
                np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=f"{pass_pairs} {k} {key}")
            np.testing.assert_array_equal(a.extra["pose3dof"], b.extra["pose3dof"])
    assert not np.array_equal(want[0][0].xy, want[1][0].xy) and not np.array_equal(want[0][0].xy, want[2][0].xy)


@pytest.mark.slow
def test_grouped_fast_path_equals_the_ungrouped_fast_forward_on_the_network():
    """The real network (seeded weights), 2 queries x 2 tiles, 4 slices: the grouped fast path
    (ground codes once per query, the rest per pair) gives predict's numbers pair by pair
    (locate on the inference copy), bit for bit: each forward sees the batches of predict's."""
    from slicecli.learned.sliceloc.data import pair_inputs
    from slicecli.learned.sliceloc.estimator import SliceLocEstimator, predict
    from slicecli.learned.sliceloc.model import SliceLocNet

    torch.manual_seed(0)
    est = SliceLocEstimator.from_net(SliceLocNet().eval(), mode="fast")
    pairs = [it for it in items() if it.ref_id in ("t0", "t2")]
    assert all(it.slicing.n == 4 for it in pairs)
    got = est.run_many(pairs)
    for it, (poses, _) in zip(pairs, got):
        sl, tl = pair_inputs(it.pano, it.tile, 4, it.prior_heading, crop=est.crop_for(it.tile.shape[0]))
        arr, _ = predict(est.runner, sl, tl, "cpu", "fast")
        np.testing.assert_array_equal(poses.extra["pose3dof"], arr)


@pytest.mark.slow
def test_onnx_grouped_path_equals_the_fast_path_to_float32_rounding(tmp_path):
    """mode=onnx runs the grouped path on two exported graphs (the ground encoder, the rest):
    on a seeded checkpoint, 2 queries x 2 tiles, the same argmax as mode=fast on every slice and
    orientations within 1e-3 deg (float32 kernels of another library: the stored-outputs test of
    the single graph measured ~2.5e-5 deg)."""
    pytest.importorskip("onnxruntime")
    from slicecli.learned.sliceloc.estimator import SliceLocEstimator
    from slicecli.learned.sliceloc.model import SliceLocNet

    torch.manual_seed(0)
    w = tmp_path / "w.pt"
    torch.save(SliceLocNet().state_dict(), w)
    pairs = [it for it in items() if it.ref_id in ("t0", "t2")]
    fast = SliceLocEstimator({"weights": str(w), "device": "cpu"}).run_many(pairs)
    onnx = SliceLocEstimator({"weights": str(w), "device": "cpu", "mode": "onnx", "export_dir": str(tmp_path)})
    got = onnx.run_many(pairs)
    assert sorted(p.name.split(".")[-2].split("-")[1] for p in tmp_path.glob("*.onnx")) == ["encoded", "ground"]
    for (a, _), (b, _) in zip(got, fast):
        pa, pb = a.extra["pose3dof"], b.extra["pose3dof"]
        np.testing.assert_array_equal(pa[:, :2], pb[:, :2])
        gap = np.degrees(np.arctan2(pa[:, 3], pa[:, 2]) - np.arctan2(pb[:, 3], pb[:, 2]))
        assert np.abs((gap + 180.0) % 360.0 - 180.0).max() < 1e-3
