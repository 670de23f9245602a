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


def test_flip_tta_is_the_plain_and_the_mirrored_embedding_side_by_side(tmp_path, one_torch_thread):
    """flip_tta: each row is [e(image), e(mirrored image)] / sqrt(2): unit norm, twice the dim,
    and dot products the mean of the plain and mirrored ones. Each half is checked against the
    plain encoder on the image and on a mirrored copy written to disk (PNG: lossless), so a
    swapped half, a mirror of the wrong axis or a missing normalisation fails."""
    import cv2

    panos = sorted((CITY / "panorama").glob("*.jpg"))[:3]
    tiles = sorted((CITY / "satellite").glob("*.png"))[:3]
    plain = LearnedEncoder(WEIGHTS, batch_size=2)
    tta = LearnedEncoder(WEIGHTS, batch_size=2, flip_tta=True)
    assert tta.dim == 2 * plain.dim and tta.fingerprint() != plain.fingerprint()
    for encode, paths in (("encode_queries", panos), ("encode_tiles", tiles)):
        mirrored = []
        for p in paths:
            m = tmp_path / f"{p.stem}-mirrored.png"
            cv2.imwrite(str(m), cv2.imread(str(p), cv2.IMREAD_COLOR)[:, ::-1])
            mirrored.append(m)
        got = getattr(tta, encode)(paths)
        a, b = getattr(plain, encode)(paths), getattr(plain, encode)(mirrored)
        assert got.shape == (3, tta.dim) and got.dtype == np.float32
        # x / sqrt(2) * sqrt(2) is x within a few float32 ulps of a unit vector's entries
        np.testing.assert_allclose(got[:, :plain.dim] * np.sqrt(2.0), a, rtol=0, atol=4 * np.finfo(np.float32).eps)
        np.testing.assert_allclose(got[:, plain.dim:] * np.sqrt(2.0), b, rtol=0, atol=4 * np.finfo(np.float32).eps)
        np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, rtol=0, atol=4 * np.finfo(np.float32).eps)
        assert np.abs(a - b).max() > 1e-3  # the mirrored image is another image: a no-op flip would show
    with pytest.raises(SlicecliError, match="flip_tta must be true or false"):
        LearnedEncoder(WEIGHTS, flip_tta="yes")
