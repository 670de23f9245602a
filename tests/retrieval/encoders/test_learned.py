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


@pytest.mark.parametrize("tta, views", [("flip", ("flip",)), ("rot180+flip", ("flip", "rot180"))])
def test_tta_rows_are_the_plain_and_each_views_embedding_side_by_side(tmp_path, one_torch_thread, tta, views):
    """tta: each row is [e(image), e(view 1 of it), ...] / sqrt(V), views in TTA_VIEWS order
    whatever the order named: unit norm, V times the dim, dot products the mean of the V
    cosines. Each block is checked against the plain encoder on a transformed copy written to
    disk (PNG: lossless), so a swapped block, a mirror of the wrong axis, a rotation that is not
    the trainer's pair (the tile turned, the panorama rolled by half its width) or a missing
    normalisation fails."""
    import cv2

    panos = sorted((CITY / "panorama").glob("*.jpg"))[:3]
    tiles = sorted((CITY / "satellite").glob("*.png"))[:3]
    plain = LearnedEncoder(WEIGHTS, batch_size=2)
    enc = LearnedEncoder(WEIGHTS, batch_size=2, tta=tta)
    V = 1 + len(views)
    assert enc.tta == views and enc.dim == V * plain.dim and enc.fingerprint() != plain.fingerprint()

    def transformed(p, view, kind):
        im = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if view == "flip":
            im = im[:, ::-1]
        elif kind == "tile":  # rot180 of a tile
            im = im[::-1, ::-1]
        else:  # rot180 of a panorama: half a turn of azimuth
            im = np.roll(im, im.shape[1] // 2, axis=1)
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


@pytest.mark.parametrize("tta", ["mirror", "flip+flip", True])
def test_a_bad_tta_is_a_one_line_error(tta):
    with pytest.raises(SlicecliError, match="tta"):
        LearnedEncoder(WEIGHTS, tta=tta)
