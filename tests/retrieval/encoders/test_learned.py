"""The learned retrieval encoder's mode=onnx: the shipped tiny checkpoint's embeddings through
ONNX Runtime equal torch's to float32 rounding, from exports cached by the checkpoint's digest."""

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.retrieval.encoders import LearnedEncoder  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
WEIGHTS = ROOT / "sample_data" / "models" / "retrieval_tiny.pt"
CITY = ROOT / "sample_data" / "vigor_synth" / "SynthA"


@pytest.mark.slow  # two exports and onnx's imports: ~5-10 s here
def test_mode_onnx_embeddings_equal_eager(tmp_path):
    """Panoramas and tiles of the sample, embedded by torch and by the two exported views: unit
    rows equal within 1e-5 (float32 rounding of a few-thousand-term sums over ~10 layers is
    ~1e-6; another image's row differs at O(0.1)); a second encoder reuses both exports."""
    pytest.importorskip("onnxruntime", reason="onnxruntime not installed (pip install 'slicecli[onnx]')")
    panos = sorted((CITY / "panorama").glob("*.jpg"))[:5]
    tiles = sorted((CITY / "satellite").glob("*.png"))[:5]
    eager = LearnedEncoder(WEIGHTS)
    onnx = LearnedEncoder(WEIGHTS, mode="onnx", export_dir=str(tmp_path), batch_size=3)
    exports = sorted(tmp_path.glob("*.onnx"))
    assert len(exports) == 2
    for a, b in ((eager.encode_queries(panos), onnx.encode_queries(panos)),
                 (eager.encode_tiles(tiles), onnx.encode_tiles(tiles))):
        assert a.shape == b.shape == (5, eager.dim)
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-5)
        assert np.abs(a[0] - a[1]).max() > 1e-2  # rows differ: a swap would show
    stamps = [p.stat().st_mtime_ns for p in exports]
    LearnedEncoder(WEIGHTS, mode="onnx", export_dir=str(tmp_path))
    assert [p.stat().st_mtime_ns for p in sorted(tmp_path.glob("*.onnx"))] == stamps


def test_mode_is_checked():
    with pytest.raises(SlicecliError, match="mode must be eager or onnx, got 'fast'"):
        LearnedEncoder(WEIGHTS, mode="fast")


D4 = ("flip", "rot180", "rot90", "rot270", "flip-rot90", "flip-rot180", "flip-rot270")


@pytest.mark.parametrize("tta, views", [("flip", ("flip",)), ("rot180+flip", ("flip", "rot180")),
                                        ("flip-rot90+rot270", ("rot270", "flip-rot90")), ("d4", D4)])
def test_tta_rows_are_the_plain_and_each_views_embedding_side_by_side(tmp_path, one_torch_thread, tta, views):
    """tta: each row is [e(image), e(view 1 of it), ...] / sqrt(V), views in TTA_VIEWS order
    whatever the order named: unit norm, V times the dim, dot products the mean of the V
    cosines. Each block is checked against the plain encoder on a transformed copy written to
    disk (PNG: lossless; the transforms by cv2, not by the encoder's code), resized to the
    network's size first as the trainer's load_images does before augment_pair, so a swapped
    block, a mirror of the wrong axis, a rotation that is not the trainer's pair (the tile turned
    k * 90 deg clockwise, the panorama rolled right by k quarters of its width, a mirror applied
    first) or a missing normalisation fails."""
    import cv2

    panos = sorted((CITY / "panorama").glob("*.jpg"))[:3]
    tiles = sorted((CITY / "satellite").glob("*.png"))[:3]
    plain = LearnedEncoder(WEIGHTS, batch_size=2)
    enc = LearnedEncoder(WEIGHTS, batch_size=2, tta=tta)
    V = 1 + len(views)
    assert enc.tta == views and enc.dim == V * plain.dim and enc.fingerprint() != plain.fingerprint()

    def transformed(p, view, kind):
        size = plain.conf.pano_size if kind == "pano" else (plain.conf.tile_size,) * 2
        im = cv2.resize(cv2.imread(str(p), cv2.IMREAD_COLOR), (size[1], size[0]), interpolation=cv2.INTER_AREA)
        if view.startswith("flip"):
            im = cv2.flip(im, 1)  # left-right
        k = {"rot90": 1, "rot180": 2, "rot270": 3}.get(view.split("-")[-1], 0)
        for _ in range(k):  # a quarter turn clockwise: north to east
            if kind == "tile":
                im = cv2.rotate(im, cv2.ROTATE_90_CLOCKWISE)
            else:  # the panorama's content at azimuth a moves to a + 90: the last quarter comes first
                q = im.shape[1] // 4
                im = np.concatenate([im[:, -q:], im[:, :-q]], axis=1)
        out = tmp_path / f"{p.stem}-{view}.png"
        cv2.imwrite(str(out), np.ascontiguousarray(im))
        return out

    eps = 4 * np.finfo(np.float32).eps  # x / sqrt(V) * sqrt(V) is x within a few ulps of a unit vector's entries
    for encode, kind, paths in (("encode_queries", "pano", panos), ("encode_tiles", "tile", tiles)):
        got = getattr(enc, encode)(paths)
        assert got.shape == (3, enc.dim) and got.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, rtol=0, atol=eps)
        want = [getattr(plain, encode)(paths)] + [getattr(plain, encode)([transformed(p, v, kind) for p in paths])
                                                  for v in views]
        for b, w in enumerate(want):
            np.testing.assert_allclose(got[:, b * plain.dim:(b + 1) * plain.dim] * np.sqrt(V), w, rtol=0, atol=eps)
            if b:
                assert np.abs(w - want[0]).max() > 1e-3  # another image: a no-op view would show
        if len(want) == 8:  # eight different looks: two views sharing one transform would show
            assert min(np.abs(want[i] - want[j]).max() for i in range(8) for j in range(i)) > 1e-3


@pytest.mark.parametrize("tta", ["mirror", "flip+flip", True, "d4+flip", "rot45"])
def test_a_bad_tta_is_a_one_line_error(tta):
    with pytest.raises(SlicecliError, match="tta"):
        LearnedEncoder(WEIGHTS, tta=tta)


V2 = ROOT / "sample_data" / "models" / "retrieval_polar_tiny_v2.pt"


def test_feature_rolls_are_each_looks_rolled_heads_and_approximate_the_turned_images(one_torch_thread):
    """feature_rolls = 4 with tta = flip: blocks [plain r0..r3, flip r0..r3] / sqrt(8); r0 of each
    look is that look's plain embedding, and roll r stands for the trainer's turn by r quarters:
    on the shipped v2 it agrees with encoding the turned image (tta rot90 / rot180 / rot270) at a
    cosine > 0.9 (measured 0.96-0.97 on a c1001 sample), while the turned looks are nearly
    orthogonal to the plain one (< 0.4; measured 0.03-0.18). A roll of the wrong direction would
    pair rot90 with rot270's image and fail the first bound."""
    panos = sorted((CITY / "panorama").glob("*.jpg"))[:4]
    tiles = sorted((CITY / "satellite").glob("*.png"))[:4]
    plain = LearnedEncoder(V2, batch_size=3)
    turned = LearnedEncoder(V2, batch_size=3, tta="flip+rot90+rot180+rot270")  # plain, flip, rot180, rot90, rot270
    rolled = LearnedEncoder(V2, batch_size=3, tta="flip", feature_rolls=4)
    d = plain.dim
    assert rolled.dim == 8 * d and rolled.fingerprint().endswith(":tta-flip:rolls-4")
    eps = 4 * np.finfo(np.float32).eps
    for encode, paths in (("encode_queries", panos), ("encode_tiles", tiles)):
        p, t, r = (getattr(e, encode)(paths) for e in (plain, turned, rolled))
        t, r = t * np.sqrt(5), r * np.sqrt(8)
        blk = lambda a, i: a[:, i * d:(i + 1) * d]  # noqa: E731
        np.testing.assert_allclose(blk(r, 0), p, rtol=0, atol=eps)
        np.testing.assert_allclose(blk(r, 4), blk(t, 1), rtol=0, atol=eps)  # the flip look, unrolled
        for q, exact in ((1, 3), (2, 2), (3, 4)):  # roll q ~ the image turned q quarters
            cos = np.sum(blk(r, q) * blk(t, exact), axis=1)
            assert cos.min() > 0.9, (encode, q, cos)
            assert np.sum(blk(t, exact) * p, axis=1).max() < 0.4, (encode, q)


@pytest.mark.parametrize("rolls", [3, 0, True, "4"])
def test_bad_feature_rolls_are_one_line_errors(rolls):
    with pytest.raises(SlicecliError, match="feature_rolls must be 1, 2 or 4"):
        LearnedEncoder(V2, feature_rolls=rolls)


def test_feature_rolls_need_the_polar_layout():
    with pytest.raises(SlicecliError, match="feature_rolls needs a polar-tiny layout.*retrieval_tiny.pt"):
        LearnedEncoder(WEIGHTS, feature_rolls=2)


@pytest.mark.slow  # two exports: ~5 s here
def test_feature_rolls_in_mode_onnx_equal_eager(tmp_path):
    """The exported views carry the rolled heads ((B, rolls, dim) outputs, exports named apart
    from the plain ones): the same rows as torch's to float32 rounding (as the plain export)."""
    pytest.importorskip("onnxruntime", reason="onnxruntime not installed (pip install 'slicecli[onnx]')")
    panos = sorted((CITY / "panorama").glob("*.jpg"))[:3]
    tiles = sorted((CITY / "satellite").glob("*.png"))[:3]
    eager = LearnedEncoder(V2, feature_rolls=4, tta="flip")
    onnx = LearnedEncoder(V2, feature_rolls=4, tta="flip", mode="onnx", export_dir=str(tmp_path), batch_size=2)
    assert sorted(p.name.split(".")[2].rsplit("-", 1)[0] for p in tmp_path.glob("*.onnx")) == [
        "retrieval-pano-rolls4", "retrieval-tile-rolls4"]
    for a, b in ((eager.encode_queries(panos), onnx.encode_queries(panos)),
                 (eager.encode_tiles(tiles), onnx.encode_tiles(tiles))):
        assert a.shape == b.shape == (3, eager.dim)
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-5)
