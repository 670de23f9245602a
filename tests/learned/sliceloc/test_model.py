"""The published Slice-Loc model: key layout, strict loading, the forward against stored outputs
of the public code, the read-out, the public input pipeline and the estimator through localize.

Float comparisons run in float64 where two computations differ only in summation order: their
gap is then bounded by ~K * 2.2e-16 relative (K = the longest accumulation, <= 12,096 terms of a
3 x 3 conv over 1,344 channels, compounded over ~100 layers), so 1e-9 relative is a bound that
holds on any x86-64 CPU whatever kernels its BLAS/oneDNN picks.
"""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("efficientnet_pytorch")

from _helpers import run_cli  # noqa: E402
from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.learned.sliceloc import model as sliceloc  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
FIXTURE = Path(__file__).parent / "fixtures" / "sliceloc_state_dict.json"
SAMPLE = ROOT / "sample_data" / "vigor_synth"
PUBLIC = Path(__file__).parent / "data"  # outputs of the public model, see its README
F64_REL = 1e-9  # see the module doc


def _public():
    """The fixture script (tests/learned/sliceloc/data/make_public_sliceloc.py): the seeded weights and
    inputs of the stored public outputs, and how they were sampled. It imports nothing of slicecli."""
    spec = importlib.util.spec_from_file_location("make_public_sliceloc", PUBLIC / "make_public_sliceloc.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return sliceloc.SliceLocNet().eval()


@pytest.fixture(scope="module")
def ddp_checkpoint(net, tmp_path_factory):
    """The net saved as DDP training saves it (``module.`` keys, a plain OrderedDict)."""
    p = tmp_path_factory.mktemp("ckpt") / "model.pt"
    torch.save({"module." + k: v for k, v in net.state_dict().items()}, p)
    return p


def test_state_dict_is_the_public_layout(net):
    fx = json.loads(FIXTURE.read_text())
    ours = [[k, list(v.shape)] for k, v in net.state_dict().items()]
    assert fx["n_tensors"] == len(fx["tensors"]) == sliceloc.N_TENSORS == 818
    assert ours == fx["tensors"]  # names, shapes and order


def test_window_cosine_equals_the_cosine_of_each_window_at_every_level():
    """Every bin k of every level against the definition written out in numpy: the cosine of
    g and the aerial channels (step k + j) mod C, j < L, at each cell."""
    g = torch.Generator().manual_seed(0)
    for L, C, step in zip((256, 128, 64, 32, 16, 16), (2048, 512, 256, 128, 128, 32), sliceloc.WINDOW_STEPS):
        gd = torch.randn(2, L, generator=g, dtype=torch.float64)
        x = torch.randn(2, C, 3, 2, generator=g, dtype=torch.float64)
        ours = sliceloc.window_cosine(gd, x, step).numpy()
        assert ours.shape == (2, 16, 3, 2)
        xn, gn = x.numpy(), gd.numpy()
        for k in range(16):
            win = xn[:, (step * k + np.arange(L)) % C]  # (2, L, 3, 2)
            want = np.einsum("bl,blhw->bhw", gn, win) / (np.linalg.norm(win, axis=1) * np.linalg.norm(gn, axis=1)[:, None, None])
            # two L-term dot products in different orders: |gap| <= 2 L eps (cosines are <= 1)
            np.testing.assert_allclose(ours[:, k], want, rtol=0, atol=2 * L * 2.3e-16)
    # closed form: a ground descriptor equal (up to scale) to bin 3's window scores 1 there
    x = torch.randn(1, 32, 1, 1, generator=g, dtype=torch.float64)
    gd = 2.5 * x[0, [(24 + j) % 32 for j in range(16)], 0, 0][None]
    s = sliceloc.window_cosine(gd, x, 8)
    assert s[0, 3, 0, 0].item() == pytest.approx(1.0, abs=1e-15)
    # step 8 over 32 channels repeats every 4 bins (the public model's finest level)
    np.testing.assert_array_equal(s[:, :4].numpy(), s[:, 4:8].numpy())


def test_aerial_cells_are_the_linear_layer_on_each_2x2_cell():
    """Cell (i, j) of the aerial map = W vec(vol[:, 2i:2i+2, 2j:2j+2]) + b, the public
    Flatten + Linear on that chunk (its (C, 2, 2) flattened C-major), written out cell by cell."""
    n64 = sliceloc.SliceLocNet().double().eval()  # cheap: only the linear layer is used
    vol = torch.randn(2, 1280, 16, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    lin = n64.sat_feature_to_descriptors[1]
    W, b = lin.weight.detach(), lin.bias.detach()
    with torch.no_grad():
        ours = n64.aerial_descriptors(vol)
    assert ours.shape == (2, 2048, 8, 8)
    want = torch.empty_like(ours)
    Wt = W.t().contiguous()
    for i in range(8):
        for j in range(8):
            want[:, :, i, j] = vol[:, :, 2 * i:2 * i + 2, 2 * j:2 * j + 2].reshape(2, -1) @ Wt + b
    # 5120-term dot products summed in other orders: |gap| <= 5120 eps sum |w x|
    bound = 5120 * 2.3e-16 * (vol.abs().max() * W.abs().sum(dim=1).max() + b.abs().max()).item()
    np.testing.assert_allclose(ours.numpy(), want.numpy(), rtol=0, atol=bound)


@pytest.fixture(scope="module")
def public_run():
    """The seeded float64 net and pair of the stored public outputs, and our forward on them."""
    pub = _public()
    n64 = sliceloc.SliceLocNet().double().eval()
    n64.load_state_dict(pub.seeded_state_dict(pub.layout()), strict=True)
    grd, sat = pub.seeded_inputs()
    with torch.no_grad():
        ours = n64(grd, sat)
    return pub, n64, grd, sat, ours


def test_forward_equals_the_stored_outputs_of_the_public_code(public_run):
    """One 512 x 512 pair in float64 through our network with the seeded weights: every output
    equals what the public CVM_Slice_Loc (its own models.py and efficientnet_pytorch) computed
    on the same weights and inputs (tests/learned/sliceloc/data/README.md). Both sides do the same
    arithmetic in other summation orders (batched matrix products vs rolled windows, unfold vs
    a loop over cells, oneDNN vs the reference kernels, SiLU vs x sigmoid(x)): F64_REL."""
    pub, _, _, _, ours = public_run
    stored = np.load(PUBLIC / "public_sliceloc_outputs.npz")
    assert int(stored["seed"]) == pub.SEED
    assert [list(t.shape) + [0] * (4 - t.dim()) for t in ours] == stored["shapes"].tolist()
    for k, name in enumerate(pub.NAMES):
        a, b = pub.sample(k, ours[k]), stored[name]
        assert a.shape == b.shape, name
        np.testing.assert_allclose(a, b, rtol=0, atol=F64_REL * np.abs(b).max(), err_msg=name)
    assert int(ours[0].argmax()) == int(stored["logits_argmax"])
    assert float(ours[0].max()) == pytest.approx(float(stored["logits_max"]), rel=F64_REL)
    heat, ori = ours[1], ours[2]
    assert heat.sum().item() == pytest.approx(float(stored["heatmap_sum"]), abs=1e-12)  # a softmax
    np.testing.assert_allclose(torch.linalg.vector_norm(ori, dim=1).numpy(), 1.0, atol=1e-12)  # unit (cos, sin)
    np.testing.assert_array_equal(ours[8][:, :4].numpy(), ours[8][:, 4:8].numpy())


@pytest.mark.slow
def test_fast_locate_equals_the_stored_outputs_and_the_forward_read_out(public_run):
    """The estimator's default path (``mode=fast``: :func:`inference_copy` with its batch norms
    folded, then :meth:`SliceLocNet.locate`, the orientation decoder on the peak's receptive field
    only) on the stored public pair: the heatmap equals the public one, the peak is the public
    logits' argmax, and the orientation there equals the whole field's (our forward, checked
    against the public code above). The folded weights and the windowed convs change only
    summation orders and one rounding of each folded weight: F64_REL. A wrong receptive window,
    border or fold shows as an O(1) error in (cos, sin)."""
    pub, n64, grd, sat, ours = public_run
    stored = np.load(PUBLIC / "public_sliceloc_outputs.npz")
    with torch.no_grad():
        heat, rows, cols, ori = sliceloc.inference_copy(n64).locate(grd, sat)
    k = pub.NAMES.index("heatmap")
    b = stored["heatmap"]
    np.testing.assert_allclose(pub.sample(k, heat), b, rtol=0, atol=F64_REL * np.abs(b).max())
    assert int(rows[0]) * 512 + int(cols[0]) == int(stored["logits_argmax"])
    want = sliceloc.read_out(ours[1], ours[2])
    got = sliceloc.read_out_at(rows, cols, ori)
    np.testing.assert_array_equal(got[:, :2], want[:, :2])
    np.testing.assert_allclose(got[:, 2:], want[:, 2:], rtol=0, atol=F64_REL)


def test_orientation_at_equals_the_whole_field_at_borders_and_inside():
    """The windowed orientation decoder against the whole field, float64, random decoder inputs
    on a 6 x 6 aerial map (a 384 px field: the decoder's layers take any map size, and the
    receptive window, 5 of 6 cells, then crops at every level): a corner, an edge and an inside pixel,
    where the window hangs over the map (zero padding's zeros must be rebuilt) or not.
    Same arithmetic in other summation orders: ~1e-13 of unit vectors."""
    g = torch.Generator().manual_seed(3)
    torch.manual_seed(0)
    net = sliceloc.SliceLocNet().double().eval()
    B, m = 3, 6
    a = torch.randn(B, 2048, m, m, generator=g, dtype=torch.float64)
    s1 = torch.randn(B, 16, m, m, generator=g, dtype=torch.float64)
    skips = [torch.randn(B, c, m * 2 ** k, m * 2 ** k, generator=g, dtype=torch.float64)
             for k, c in zip(range(1, 6), (320, 112, 40, 24, 16))]
    rows, cols = torch.tensor([0, 383, 200]), torch.tensor([383, 64, 129])
    with torch.no_grad():
        field = net.orientation_field(s1, a, skips)
        at = net.orientation_at(s1, a, skips, rows, cols)
    assert field.shape == (B, 2, 64 * m, 64 * m) and at.shape == (B, 2)
    want = field[torch.arange(B), :, rows, cols]
    np.testing.assert_allclose(at.numpy(), want.numpy(), rtol=0, atol=1e-12)
    # the field varies over a window: a neighbour's value would not pass
    assert (field[torch.arange(B), :, rows, (cols + 1) % 384] - want).abs().max() > 1e-6


def test_read_out_is_argmax_col_row_and_the_field_there():
    heat = torch.zeros(2, 1, 6, 8)
    heat[0, 0, 3, 5] = 2.0
    heat[0, 0, 4, 1] = 2.0  # a later tie: the first maximum (row-major) wins
    heat[1, 0, 0, 7] = 1.0
    ori = torch.zeros(2, 2, 6, 8)
    ori[0, :, 3, 5] = torch.tensor([0.5, -0.75])  # binary fractions: exact in float32
    ori[1, :, 0, 7] = torch.tensor([-1.0, 0.0])
    np.testing.assert_array_equal(sliceloc.read_out(heat, ori), [[5, 3, 0.5, -0.75], [7, 0, -1.0, 0.0]])


def test_load_sliceloc_plain_ddp_and_wrapped(net, ddp_checkpoint, tmp_path):
    loaded = sliceloc.load_sliceloc(ddp_checkpoint, device="cpu")
    assert not loaded.training
    ref = net.state_dict()
    assert all(torch.equal(v, ref[k]) for k, v in loaded.state_dict().items())
    wrapped = tmp_path / "wrapped.pt"
    torch.save({"state_dict": net.state_dict(), "epoch": 3}, wrapped)
    again = sliceloc.load_sliceloc(wrapped, device="cpu")
    assert all(torch.equal(v, ref[k]) for k, v in again.state_dict().items())
    # {"model": ...} and plain dicts go through the same extraction (in memory: no 240 MB writes)
    from slicecli.learned.checkpoint import extract_state_dict

    for obj in ({"model": ref}, dict(ref)):
        assert list(extract_state_dict(obj)) == list(ref)


@pytest.mark.parametrize("edit, fragment", [
    (lambda sd: [sd.pop(k) for k in list(sd)[:3]], "3 missing (grd_efficientnet._conv_stem.weight"),
    (lambda sd: sd.update({"extra.weight": torch.zeros(1)}), "1 unexpected (extra.weight)"),
    (lambda sd: sd.update({"deconv1.weight": torch.zeros(33, 16, 3, 3)}),
     "1 shape mismatch(es) file vs model (deconv1.weight (33, 16, 3, 3) vs (33, 16, 2, 2))"),
])
def test_mismatch_messages_name_the_first_keys_with_counts(net, edit, fragment):
    from slicecli.learned.checkpoint import check_state_dict

    sd = dict(net.state_dict())
    edit(sd)
    with pytest.raises(SlicecliError) as e:
        check_state_dict(net, sd, "m.pt", what="published Slice-Loc model (CVM_Slice_Loc)")
    msg = str(e.value)
    assert fragment in msg and "m.pt" in msg and "\n" not in msg


def test_a_checkpoint_of_another_model_is_refused_in_one_line(tmp_path, capsys):
    """The public script would load nothing from it (strict=False) and run on random weights."""
    out = tmp_path / "LOC.csv"
    wrong = ROOT / "sample_data" / "models" / "slice_tiny.pt"
    code, _, err = run_cli(capsys, "localize", "--root", SAMPLE, "--city", "SynthA", "--estimator", "slice-loc",
                           "--estimator-set", f"weights={wrong}", "--limit", 1, "--out", out)
    lines = err.strip().splitlines()
    assert code != 0 and len(lines) == 1 and "slice_tiny.pt" in lines[0]
    assert "818 missing" in lines[0] and "unexpected" in lines[0] and "Traceback" not in err
    assert not out.exists() and not list(tmp_path.iterdir())
    code, _, err = run_cli(capsys, "localize", "--root", SAMPLE, "--city", "SynthA", "--estimator", "slice-loc",
                           "--estimator-set", "weights=nowhere.pt", "--limit", 1, "--out", out)
    assert code != 0 and "nowhere.pt" in err and "not found" in err and not out.exists()


# --- the public input pipeline -----------------------------------------------------------------
def test_prepared_tile_puts_a_point_where_the_restoration_reads_it_back():
    """A bright block at tile px c goes, in slice i's network tile, to where the public read-out
    + restoration maps back to c, within the public code's own half-pixel conventions: PIL
    rotates about the continuous centre (pixel 319.5 of 640) and resizes pixel-centre aligned
    (512 px p is 640 px 1.25 p + 0.125), while the restoration rotates about 512-px pixel 256
    (= 640-px 320.125) and scales by 1.25: a centre 0.625 * sqrt(2) = 0.88 px off moves a point
    by up to 2 * 0.88 = 1.77 px under a rotation, plus 0.125 * sqrt(2) = 0.18 px of scale, plus
    <= 0.5 px of nearest-neighbour rotation of the block: 2.5 px bounds it. The network learned
    these same conventions (its targets are made with them), so they are kept."""
    from slicecli.interop import restore_slice_loc
    from slicecli.learned.sliceloc.data import prepare_tile

    tile = np.zeros((640, 640, 3), np.uint8)
    c = np.array([400.0, 200.0])
    tile[199:202, 399:402] = 255
    for i in range(12):
        net_tile = prepare_tile(tile, i, 12)
        assert net_tile.shape == (512, 512, 3)
        w = net_tile[..., 0].astype(float)
        ys, xs = np.nonzero(w > 0)
        p = np.array([(xs * w[ys, xs]).sum(), (ys * w[ys, xs]).sum()]) / w[ys, xs].sum()
        arr = np.zeros((12, 4))
        arr[:, 2] = 1.0
        arr[i, :2] = p
        xy, _ = restore_slice_loc(arr)
        assert np.hypot(*(xy[i] * 640 / 512 - c)) < 2.5, i


def test_prepared_tile_shift_and_crop():
    from slicecli.learned.sliceloc.data import prepare_tile, tile_rotation

    assert tile_rotation(0, 12) == 90.0 and tile_rotation(9, 12) == 0.0 and tile_rotation(3, 12, 30.0) == 210.0
    tile = np.zeros((800, 800, 3), np.uint8)
    tile[100, 700] = (0, 0, 255)  # red in BGR
    # slice 9 of 12 rotates by 360 = identity; shift (-20, 30) moves the pixel to (680, 130);
    # the 640 centre crop starts at 80 and the resize to 640 keeps the scale
    out = prepare_tile(tile, 9, 12, shift=(-20.0, 30.0), crop=640, out=640)
    ys, xs = np.nonzero(out[..., 0])
    assert (int(xs.mean() + 0.5), int(ys.mean() + 0.5)) == (680 - 80, 130 - 80)
    assert out[ys[0], xs[0]].tolist()[1:] == [0, 0]  # RGB out: the red channel only


# four colours, BGR in the images; our slice k looks along heading + 90 k and sees colour k
COLOURS_BGR = np.array([[0, 0, 255], [0, 255, 0], [255, 0, 0], [255, 255, 255]], np.uint8)


class ColourNet(torch.nn.Module):
    """A stand-in that does the Slice-Loc task on a toy world: it reads which of four colours its
    ground slice mostly shows, puts the heatmap peak on the tile pixel of that colour and
    answers the trained orientation ``o = 90 + r`` everywhere (the target the trainer makes for a
    panorama rolled by r, :func:`slicecli.learned.sliceloc.data.sliceloc_samples`)."""

    def __init__(self, r_deg):
        super().__init__()
        self.o = np.radians(90.0 + r_deg)

    def forward(self, grd, sat):
        from slicecli.learned.runtime import IMAGENET_MEAN, IMAGENET_STD

        mean, std = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
        g, t = grd * std + mean, sat * std + mean  # back to [0, 1] RGB
        protos = torch.from_numpy(COLOURS_BGR[:, ::-1] / 255.0).float()  # (4, 3) RGB
        m = g.mean(dim=(2, 3))
        k = torch.nn.functional.cosine_similarity(m[:, None], protos[None], dim=2).argmax(dim=1)
        logits = -50.0 * ((t - protos[k][:, :, None, None]) ** 2).sum(dim=1)  # (B, 512, 512)
        B, H, W = logits.shape
        heat = torch.softmax(logits.flatten(1), dim=1).reshape(B, 1, H, W)
        ori = torch.tensor([np.cos(self.o), np.sin(self.o)], dtype=torch.float32).view(1, 2, 1, 1).expand(B, 2, H, W)
        return logits.flatten(1), heat, ori


def _colour_world(S, heading, cam, R=60.0):
    """A panorama whose centre faces ``heading`` coloured by the nearest of the four directions
    heading + 90 k, and an S px black tile with a Gaussian blob of colour k at ``cam`` + R px
    along azimuth heading + 90 k (x east, y south). Returns pano, tile, markers (4, 2) tile px."""
    W = 1024
    rel = (np.arange(W) + 0.5) / W * 360.0 - 180.0  # azimuth of each column from the centre's
    k = np.round(rel / 90.0).astype(int) % 4
    pano = np.broadcast_to(COLOURS_BGR[k][None], (W // 2, W, 3)).copy()
    az = np.radians(heading + 90.0 * np.arange(4))
    markers = np.asarray(cam, float) + R * np.stack([np.sin(az), -np.cos(az)], axis=1)
    yy, xx = np.mgrid[:S, :S]
    tile = np.zeros((S, S, 3))
    for c, (mx, my) in zip(COLOURS_BGR, markers):
        tile += np.exp(-((xx - mx) ** 2 + (yy - my) ** 2) / (2 * 2.0 ** 2))[..., None] * c
    return pano, np.clip(tile + 0.5, 0, 255).astype(np.uint8), markers


@pytest.mark.parametrize("S", [700, 400])
def test_estimator_and_import_poses_find_the_marker_each_slice_sees(S, tmp_path, capsys):
    """Each side against the toy world's truth, not against each other: our slice k must come
    back at the marker of the direction it looks along (heading + 90 k), with the panorama's
    heading, through the estimator (prior 30, true heading 50: a roll of 20) and through its
    Pose3DoF arrays read by import-poses (prior 0, heading 20; the CLI has no prior). 700 px:
    the public 640 px crop; 400: the whole tile. Bound 3.5 tile px: the prepared tile's
    half-pixel conventions (2.5 px, see test_prepared_tile_puts_a_point_where_the_restoration_
    reads_it_back) plus the argmax on whole frame px (0.5 sqrt 2 frame px = 0.88 tile px at the
    640 crop). Headings: (cos, sin) in float32, 1e-4 deg."""
    from slicecli.estimators import PairInput
    from slicecli.learned.sliceloc.estimator import SliceLocEstimator
    from slicecli.slicing import SliceConf

    cam = (S / 2 + 15.0, S / 2 - 20.0)
    for prior, heading in ((30.0, 50.0), (0.0, 20.0)):
        pano, tile, markers = _colour_world(S, heading, cam)
        est = SliceLocEstimator.from_net(ColourNet(heading - prior))
        poses, _ = est.run(PairInput("q0", "t0", pano, tile, 0.275, 2.5, prior, 50.0, SliceConf(n=4)))
        err = np.hypot(*(poses.xy - markers).T)
        assert np.all(err < 3.5), (prior, err)
        np.testing.assert_allclose(poses.heading, heading, rtol=0, atol=1e-4)
    # import-poses on the prior-0 run's arrays (the last loop pass)
    src = tmp_path / "Pose3DoF"
    src.mkdir()
    np.save(src / "q0.npy", poses.extra["pose3dof"])
    out = tmp_path / "imported.csv"
    args = ["import-poses", src, "--tile-size", S, "--out", out] + (["--crop-size", 640] if S > 640 else [])
    code, _, err = run_cli(capsys, *args)
    assert code == 0, err
    df = pd.read_csv(out).sort_values("slice")
    assert df["slice"].tolist() == [0, 1, 2, 3]
    assert np.all(np.hypot(*(df[["x", "y"]].to_numpy() - markers).T) < 3.5)
    np.testing.assert_allclose(df["heading"].to_numpy(), heading, rtol=0, atol=1e-4)


def test_localize_with_a_released_style_checkpoint(ddp_checkpoint, tmp_path, capsys):
    """localize --estimator slice-loc on the sample: a DDP checkpoint loads, every slice gets a
    pose, and the run is recorded as slice-loc."""
    out = tmp_path / "LOC.csv"
    code, _, err = run_cli(capsys, "localize", "--root", SAMPLE, "--city", "SynthA", "--estimator", "slice-loc",
                           "--estimator-set", f"weights={ddp_checkpoint}", "--slices", 4, "--limit", 1,
                           "--no-progress", "--out", out)
    assert code == 0, err
    loc = pd.read_csv(out)
    poses = pd.read_csv(tmp_path / "LOC.poses.csv")
    assert len(loc) == 1 and len(poses) == 4 and poses[["x", "y", "heading"]].notna().all().all()
    meta = json.loads((tmp_path / "LOC.meta.json").read_text())
    assert meta["settings"]["estimator"] == "slice-loc"


class MixNet(torch.nn.Module):
    """A stand-in for SliceLocNet with its input and output contract (the real net takes ~20 s
    per float64 forward of a few slices on a CPU): one seeded 1 x 1 conv over both views, so
    every output pixel depends on the pair; per-sample kernels only (a matrix product per
    image for float64 convolutions, row-wise softmax)."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(5)
        self.conv = torch.nn.Conv2d(6, 3, 1)

    def forward(self, grd, sat):
        y = self.conv(torch.cat([grd, sat], dim=1))
        logits = y[:, 0].flatten(1)
        heat = torch.softmax(logits, dim=-1).reshape(y.shape[0], 1, *y.shape[2:])
        return logits, heat, torch.nn.functional.normalize(y[:, 1:3], p=2, dim=1)


def _pairs():
    """Three different pairs: other panoramas and tiles, slice counts 4 / 6 / 4, priors, and one
    700 px tile (the 640 px public crop) among 256 px ones (the whole tile)."""
    import cv2

    from slicecli.estimators import PairInput
    from slicecli.slicing import SliceConf

    panos = sorted((SAMPLE / "SynthA" / "panorama").glob("*.jpg"))[:3]
    tiles = sorted((SAMPLE / "SynthA" / "satellite").glob("*.png"))[:3]
    out = []
    for k, (p, t, n, prior) in enumerate(zip(panos, tiles, (4, 6, 4), (0.0, 30.0, -50.0))):
        tile = cv2.imread(str(t))
        if k == 1:
            tile = cv2.resize(tile, (700, 700), interpolation=cv2.INTER_LINEAR)
        out.append(PairInput(f"q{k}", f"t{k}", cv2.imread(str(p)), tile, 0.275, 2.5, prior, 50.0, SliceConf(n=n)))
    return out


def test_precision_float64_setting_gives_a_float64_net(ddp_checkpoint):
    from slicecli.learned.sliceloc.estimator import SliceLocEstimator

    est = SliceLocEstimator({"weights": str(ddp_checkpoint), "device": "cpu", "precision": "float64"})
    assert {p.dtype for p in est.net.parameters()} == {torch.float64}


def test_mode_setting(net, ddp_checkpoint):
    """mode=fast (the default) runs the inference copy (no batch norm left) and keeps the loaded
    net in the public layout; mode=eager runs the net itself; anything else: one line."""
    from slicecli.learned.sliceloc.estimator import SliceLocEstimator

    est = SliceLocEstimator({"weights": str(ddp_checkpoint), "device": "cpu"})
    assert est.mode == "fast" and est.runner is not est.net
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in est.runner.modules())
    assert len(est.net.state_dict()) == sliceloc.N_TENSORS
    assert SliceLocEstimator.from_net(net, mode="eager").runner is net
    with pytest.raises(SlicecliError, match="mode must be one of fast, eager, onnx, got 'turbo'"):
        SliceLocEstimator({"weights": str(ddp_checkpoint), "mode": "turbo"})


def test_precision_bf16_is_refused_on_a_cpu_without_bf16_units(ddp_checkpoint, tmp_path, capsys):
    """Emulated bf16 is slower than float32: localize stops in one line naming the missing flags,
    before any pair is localized."""
    from slicecli.learned.runtime import CPU_BF16_FLAGS, cpu_flags

    if cpu_flags() & set(CPU_BF16_FLAGS):
        pytest.skip("this CPU has bf16 units")
    out = tmp_path / "LOC.csv"
    code, _, err = run_cli(capsys, "localize", "--root", SAMPLE, "--city", "SynthA", "--estimator", "slice-loc",
                           "--estimator-set", f"weights={ddp_checkpoint}", "--estimator-set", "device=cpu",
                           "--estimator-set", "precision=bf16", "--limit", 1, "--no-progress", "--out", out)
    lines = err.strip().splitlines()
    assert code != 0 and len(lines) == 1 and "avx512_bf16" in lines[0] and "amx_bf16" in lines[0], err
    assert "Traceback" not in err and not out.exists()


def test_run_many_equals_one_pair_at_a_time_in_float64():
    """Several pairs in one forward (the default on a GPU) = each pair alone, in the items'
    order: every array of every pair. In float64 with per-sample kernels the batched and the
    single forward do the same operations on each image, so the outputs are bitwise equal (the
    read-out and the conversion are per pair numpy)."""
    from slicecli.learned.sliceloc.estimator import SliceLocEstimator

    est = SliceLocEstimator.from_net(MixNet().double().eval())
    items = _pairs()
    est.pass_pairs = len(items)  # all three in one forward (a CPU's default is one pair per pass)
    many = est.run_many(items)
    one = [est.run(it) for it in items]
    assert len(many) == len(items)
    for k, ((a, sa), (b, sb)) in enumerate(zip(many, one)):
        assert sa is None and sb is None
        assert a.xy.shape == (items[k].slicing.n, 2), k
        np.testing.assert_array_equal(a.xy, b.xy, err_msg=str(k))
        np.testing.assert_array_equal(a.heading, b.heading, err_msg=str(k))
        np.testing.assert_array_equal(a.score, b.score, err_msg=str(k))
        np.testing.assert_array_equal(a.extra["pose3dof"], b.extra["pose3dof"], err_msg=str(k))
    # the pairs differ, so a swap or a shifted slice range would show
    assert not np.allclose(one[0][0].xy, one[2][0].xy)
    assert not np.allclose(one[0][0].score, one[2][0].score)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_forward_and_estimator_match_the_cpu(net, ddp_checkpoint):
    """On a GPU: the same outputs as on the CPU (float32; cuDNN's kernels sum in other orders,
    so the bound is float32 rounding compounded over the net: 1e-4 of the field's scale), and
    the estimator runs there with several pairs per pass."""
    import copy

    import cv2

    from slicecli.estimators import PairInput
    from slicecli.learned.sliceloc.estimator import SliceLocEstimator
    from slicecli.slicing import SliceConf

    g = torch.Generator().manual_seed(3)
    grd, sat = torch.randn(2, 3, 512, 512, generator=g), torch.randn(2, 3, 512, 512, generator=g)
    gpu = copy.deepcopy(net).cuda()
    with torch.no_grad():
        a, b = net(grd, sat), gpu(grd.cuda(), sat.cuda())
    for i in (1, 2):
        ref = a[i]
        np.testing.assert_allclose(b[i].cpu().numpy(), ref.numpy(), rtol=0, atol=1e-4 * ref.abs().max().item())
    est = SliceLocEstimator({"weights": str(ddp_checkpoint), "device": "cuda"})
    pano = cv2.imread(str(next((SAMPLE / "SynthA" / "panorama").glob("*.jpg"))))
    tile = cv2.imread(str(next((SAMPLE / "SynthA" / "satellite").glob("*.png"))))
    items = [PairInput(f"q{k}", "t", pano, tile, 0.275, 2.5, 0.0, 50.0, SliceConf(n=4)) for k in range(3)]
    out = est.run_many(items)
    assert len(out) == 3 and all(p.xy.shape == (4, 2) for p, _ in out)


def test_mode_onnx_without_onnxruntime_is_one_line(tmp_path, capsys, monkeypatch):
    """localize with mode=onnx where onnxruntime is missing stops in one line naming the extra,
    before the checkpoint is read (it is not even there) and before any pair is localized."""
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    out = tmp_path / "LOC.csv"
    code, _, err = run_cli(capsys, "localize", "--root", SAMPLE, "--city", "SynthA", "--estimator", "slice-loc",
                           "--estimator-set", f"weights={tmp_path / 'absent.pt'}", "--estimator-set", "mode=onnx",
                           "--limit", 1, "--no-progress", "--out", out)
    lines = err.strip().splitlines()
    assert code != 0 and len(lines) == 1 and "pip install 'slicecli[onnx]'" in lines[0], err
    assert "Traceback" not in err and not out.exists()


@pytest.mark.slow
def test_mode_onnx_equals_the_stored_outputs_to_float32_rounding(public_run, tmp_path):
    """mode=onnx (the fast mode's locate exported to ONNX as two graphs, the ground encoder and
    the rest, run by ONNX Runtime) on the stored
    public pair with the seeded weights in float32: the peak is the public logits' argmax and
    the heatmap and the orientation there are as close to the float64 reference as torch's own
    float32 forward is (both are float32 evaluations of the same sums in other orders: within
    4x torch's gap plus 8 float32 ulp of the values' scale). A wrong export (a missed fold,
    window, or a shape frozen at the traced size) shows as an O(1) error or a moved peak. The
    second estimator finds the cached export (same weights digest) instead of exporting."""
    onnx = pytest.importorskip("onnxruntime", reason="onnxruntime not installed (pip install 'slicecli[onnx]')")
    del onnx
    from slicecli.learned.sliceloc.estimator import SliceLocEstimator

    pub, n64, grd, sat, ours = public_run
    stored = np.load(PUBLIC / "public_sliceloc_outputs.npz")
    w = tmp_path / "seeded.pt"
    torch.save({k: v.float() for k, v in n64.state_dict().items()}, w)  # the shared fixture's net stays float64
    est = SliceLocEstimator({"weights": str(w), "mode": "onnx", "export_dir": str(tmp_path / "x")})
    exports = sorted((tmp_path / "x").glob("*.onnx"))
    assert est.net is None and len(exports) == 2  # the ground encoder and the rest (grouped by query)
    stamps = [e.stat().st_mtime_ns for e in exports]
    heat, rows, cols, ori = est.runner.locate(grd.float(), sat.float())
    n32 = sliceloc.SliceLocNet().eval()
    n32.load_state_dict(torch.load(w))
    with torch.no_grad():
        o32 = n32(grd.float(), sat.float())
    assert int(rows[0]) * 512 + int(cols[0]) == int(stored["logits_argmax"])
    ulp = 8 * np.finfo(np.float32).eps
    r, c = int(rows[0]), int(cols[0])
    for got, ref, f32 in ((heat, ours[1], o32[1]), (ori, ours[2][:, :, r, c], o32[2][:, :, r, c])):
        scale = ref.abs().max().item()
        gap32 = (f32.double() - ref).abs().max().item()
        assert (got.double() - ref).abs().max().item() <= 4 * gap32 + ulp * scale, (gap32, scale)
    again = SliceLocEstimator({"weights": str(w), "mode": "onnx", "export_dir": str(tmp_path / "x")})
    assert sorted((tmp_path / "x").glob("*.onnx")) == exports and [e.stat().st_mtime_ns for e in exports] == stamps
    assert again.runner is not None
