"""ONNX Runtime export and sessions (slicecli.learned.onnxrt): the one-line refusal without the
extra, the export cache keyed by the weights' digest, and a small graph of the kinds of ops the
Slice-Loc export holds (convs, a softmax, an argmax, a gather at data-dependent indices, symbolic
batch and spatial sizes) equal to its torch module to float32 rounding. The whole Slice-Loc
graph: tests/learned/sliceloc/test_model.py (slow: its export takes ~10-20 s here)."""

import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.learned import onnxrt  # noqa: E402

try:
    import onnx  # noqa: F401
    import onnxruntime  # noqa: F401

    HAVE_ORT = True
except ImportError:
    HAVE_ORT = False
needs_ort = pytest.mark.skipif(not HAVE_ORT, reason="onnxruntime/onnx not installed (pip install 'slicecli[onnx]')")


class Peak(torch.nn.Module):
    """A conv, a softmax over all pixels, its argmax, and a 3 x 3 window of a second conv's map
    read around it (clamped at the borders): locate's op kinds in miniature."""

    def __init__(self):
        super().__init__()
        self.a = torch.nn.Conv2d(3, 4, 3, padding=1)
        self.b = torch.nn.Conv2d(4, 1, 3, padding=1)
        self.c = torch.nn.Conv2d(4, 2, 3, padding=1)

    def forward(self, x):
        f = torch.relu(self.a(x))
        logits = self.b(f).flatten(1)
        heat = torch.softmax(logits, dim=1)
        flat = heat.argmax(dim=1)
        W = x.shape[-1]
        rows, cols = flat // W, flat % W
        o = self.c(f)
        ar = torch.arange(3)
        r = (rows[:, None] - 1 + ar).clamp(0, x.shape[-2] - 1)
        c = (cols[:, None] - 1 + ar).clamp(0, W - 1)
        b = torch.arange(x.shape[0])[:, None, None]
        win = o[b, :, r[:, :, None], c[:, None, :]]  # (B, 3, 3, 2)
        return heat.amax(dim=1), rows, cols, win.sum(dim=(1, 2))


IO = (("x",), ("peak", "rows", "cols", "win"),
      {"x": {0: "b", 2: "h", 3: "w"}, "peak": {0: "b"}, "rows": {0: "b"}, "cols": {0: "b"}, "win": {0: "b"}})


def _weights(tmp_path, seed):
    torch.manual_seed(seed)
    m = Peak().eval()
    p = tmp_path / "w.pt"
    torch.save(m.state_dict(), p)
    return m, p


def test_require_refuses_in_one_line_naming_the_extra(monkeypatch):
    """Without onnxruntime a mode that needs it stops in one line naming what needed it and the
    pip extra (not an ImportError traceback)."""
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(SlicecliError) as e:
        onnxrt.require("slice-loc mode=onnx")
    msg = str(e.value)
    assert "\n" not in msg and "slice-loc mode=onnx" in msg and "pip install 'slicecli[onnx]'" in msg, msg


def test_export_path_is_keyed_by_the_weights_digest_and_the_graph_tag(tmp_path, monkeypatch):
    """The cache file name changes with the checkpoint's bytes (same name, other weights), the
    graph's name and EXPORT_VERSION; it is next to the weights unless a folder is given. A stale
    export would otherwise run old weights silently."""
    _, p = _weights(tmp_path, 0)
    a = onnxrt.export_path(p, "g")
    assert a.parent == tmp_path and a.name.startswith("w.") and a.suffix == ".onnx"
    assert onnxrt.export_path(p, "g") == a  # deterministic
    assert onnxrt.export_path(p, "h") != a
    assert onnxrt.export_path(p, "g", tmp_path / "cache").parent == tmp_path / "cache"
    monkeypatch.setattr(onnxrt, "EXPORT_VERSION", onnxrt.EXPORT_VERSION + 1)
    assert onnxrt.export_path(p, "g") != a
    monkeypatch.undo()
    # an edit of the traced model code (no version bumped by hand) must not reuse the old graph
    monkeypatch.setattr(onnxrt, "code_digest", lambda: "edited")
    assert onnxrt.export_path(p, "g") != a
    monkeypatch.undo()
    _weights(tmp_path, 1)  # same file name, other bytes
    assert onnxrt.export_path(p, "g") != a
    with pytest.raises(SlicecliError, match="cannot read the weights"):
        onnxrt.export_path(tmp_path / "missing.pt", "g")


@needs_ort
def test_cached_export_exports_once_per_checkpoint_and_equals_torch(tmp_path):
    """First call exports, a second finds the file; a changed checkpoint exports anew and runs
    its own weights. The session's outputs equal the torch module's at other batch and spatial
    sizes than the traced one (symbolic shapes): argmax and window indices exactly, floats to
    float32 rounding of these short sums (27- and 36-term dot products: 1e-5 relative is ~100
    ulp, while another pixel's or another checkpoint's values differ at O(1))."""
    m, p = _weights(tmp_path, 0)
    ex = (torch.randn(1, 3, 6, 5),)
    path = onnxrt.export_path(p, "peak")
    m.train()  # a wrapper fresh from its constructor: the export must not leave it (or its net) training
    assert onnxrt.cached_export(path, m, ex, *IO) is True
    assert not any(k.training for k in m.modules())
    assert onnxrt.cached_export(path, m, ex, *IO) is False
    x = torch.randn(3, 3, 9, 11, generator=torch.Generator().manual_seed(2))
    got = onnxrt.OrtGraph(path, threads=1)(x)
    with torch.no_grad():
        want = m(x)
    for g, w in zip(got, want):
        assert g.shape == w.shape and g.dtype == w.dtype
    np.testing.assert_array_equal(got[1].numpy(), want[1].numpy())
    np.testing.assert_array_equal(got[2].numpy(), want[2].numpy())
    for k in (0, 3):
        np.testing.assert_allclose(got[k].numpy(), want[k].numpy(), rtol=1e-5, atol=1e-6)
    m1, _ = _weights(tmp_path, 1)
    path1 = onnxrt.export_path(p, "peak")
    assert path1 != path and onnxrt.cached_export(path1, m1, ex, *IO) is True
    with torch.no_grad():
        want1 = m1(x)
    got1 = onnxrt.OrtGraph(path1, threads=1)(x)
    np.testing.assert_allclose(got1[3].numpy(), want1[3].numpy(), rtol=1e-5, atol=1e-6)
    assert np.abs(want1[3].numpy() - want[3].numpy()).max() > 1e-3  # the two checkpoints differ
    assert sorted(f.name for f in tmp_path.iterdir() if ".tmp" in f.name) == []  # nothing left over


@needs_ort
def test_unwritable_export_folder_is_one_line(tmp_path):
    """The export folder must be writable: one line naming it and the export_dir setting."""
    m, p = _weights(tmp_path, 0)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(SlicecliError) as e:
        onnxrt.cached_export(blocker / "sub" / "g.onnx", m, (torch.randn(1, 3, 6, 5),), *IO)
    assert "\n" not in str(e.value) and "export_dir" in str(e.value)


def test_code_digest_covers_the_traced_model_code():
    """The cache key hashes the source of the networks' packages: the model files the exports
    trace are among the hashed ones (else an edit of SliceLocNet.locate would reuse a stale graph)."""
    from pathlib import Path

    import slicecli

    root = Path(slicecli.__file__).parent
    hashed = {f.relative_to(root).as_posix() for pkg in onnxrt.TRACED_CODE for f in (root / pkg).rglob("*.py")}
    for f in ("learned/sliceloc/model.py", "learned/sliceloc/estimator.py", "learned/ccvpe/model.py",
              "learned/backbones.py", "retrieval/net.py"):
        assert f in hashed, f"{f} is not in the export cache key"
    assert len(onnxrt.code_digest()) == 16


@needs_ort
def test_damaged_export_is_one_line_naming_it(tmp_path):
    """A truncated or foreign cache file is a one-line error naming the file and saying to delete
    it (onnxruntime's own exception would read as an internal error, on every run)."""
    bad = tmp_path / "w.0123.g.onnx"
    bad.write_bytes(b"not a protobuf")
    with pytest.raises(SlicecliError) as e:
        onnxrt.OrtGraph(bad, threads=1)
    assert "\n" not in str(e.value) and str(bad) in str(e.value) and "delete it" in str(e.value), str(e.value)
