"""The ``sample4geo`` encoder on a stand-in model, and its strict state-dict loading."""
import sys

import numpy as np
import pytest

from slicecli.errors import SlicecliError
from slicecli.retrieval.encoders import (Sample4GeoEncoder, diff_state_dict, key_report, load_strict, make_encoder,
                                         unwrap_state_dict)


def _torch():
    """torch for the tests below only: the torch-free tests above run without it
    (``make test TORCH=``)."""
    return pytest.importorskip("torch")


def _tiny_net(d=8, record=None):
    """Stand-in for timm convnext_base: same call signature (images -> (B, D) features); with
    ``record`` (a list) it keeps every input batch it sees."""
    torch = _torch()

    class TinyNet(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.stem = torch.nn.Sequential(torch.nn.Conv2d(3, d, 4, 4))
            self.head = torch.nn.Linear(d, d)

        def forward(self, x):
            if record is not None:
                record.append(x.detach().clone())
            return self.head(self.stem(x).mean(dim=(2, 3)))

    return TinyNet()


def TinyNet():  # noqa: N802 (used like the class it builds)
    return _tiny_net()


def _ckpt(model, prefix="model."):
    torch = _torch()
    sd = {prefix + k: v.clone() for k, v in model.state_dict().items()}
    sd["logit_scale"] = torch.tensor(3.0)
    return sd


def test_diff_state_dict_reports_every_problem():
    torch = _torch()
    net = TinyNet()
    own = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    sd = _ckpt(net)
    assert diff_state_dict(own, sd) == ([], [], [])
    del sd["model.head.bias"]
    sd["model.head.extra"] = torch.zeros(2)
    sd["model.stem.0.weight"] = torch.zeros(8, 3, 2, 2)
    missing, unexpected, mism = diff_state_dict(own, sd)
    assert missing == ["model.head.bias"] and unexpected == ["model.head.extra"]
    assert mism == [("model.stem.0.weight", (8, 3, 2, 2), (8, 3, 4, 4))]
    rep = key_report(missing, unexpected, mism)
    assert "1 missing key(s): model.head.bias" in rep and "1 unexpected key(s): model.head.extra" in rep
    assert "model.stem.0.weight [8, 3, 2, 2] vs model [8, 3, 4, 4]" in rep


def test_load_strict_loads_or_names_the_keys(tmp_path):
    torch = _torch()
    src, dst = TinyNet(), TinyNet()
    load_strict(dst, _ckpt(src), path="ck.pth")
    assert torch.equal(dst.head.weight, src.head.weight)
    with pytest.raises(SlicecliError, match=r"ck.pth: checkpoint does not fit .*4 missing.*no key starts with 'model.'"):
        load_strict(TinyNet(), _ckpt(src, prefix="backbone."), path="ck.pth")
    many = _ckpt(src)
    for i in range(9):
        many[f"model.junk{i}"] = torch.zeros(1)
    with pytest.raises(SlicecliError, match=r"9 unexpected key\(s\): model.junk0, .*\(\+4\)"):
        load_strict(TinyNet(), many)


def test_unwrap_state_dict():
    _torch()
    net = TinyNet()
    sd = _ckpt(net)
    ddp = {"module." + k: v for k, v in sd.items()}
    assert set(unwrap_state_dict(ddp)) == set(sd)
    assert set(unwrap_state_dict({"state_dict": sd, "epoch": 3})) == set(sd)
    with pytest.raises(SlicecliError, match="not a state_dict"):
        unwrap_state_dict([1, 2])


def test_sample4geo_encoder_with_a_stand_in_model(tmp_path):
    """The documented input: panoramas resized to 384 x 768, tiles to 384 x 384, RGB, ImageNet
    mean/std; outputs L2-normalised."""
    import cv2

    torch = _torch()
    seen = []
    src = _tiny_net()
    ck = tmp_path / "weights.pth"
    torch.save(_ckpt(src), ck)
    enc = Sample4GeoEncoder(ck, model_factory=lambda: _tiny_net(record=seen), device="cpu", batch_size=2)
    assert enc.dim == 8 and "sample4geo:convnext_base:dim=8" in enc.fingerprint()
    enc.progress = False
    bgr = (10, 100, 200)
    paths = []
    for i in range(3):
        p = tmp_path / f"p{i},1,2,.jpg"
        cv2.imwrite(str(p), np.full((40, 80, 3), bgr, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 100])
        paths.append(p)
    seen.clear()
    e = enc.encode_queries(paths)
    assert e.shape == (3, 8) and np.allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    assert [tuple(x.shape) for x in seen] == [(2, 3, 384, 768), (1, 3, 384, 768)]
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    want = (np.array(bgr[::-1]) / 255.0 - mean) / std  # RGB order, then ImageNet statistics
    got = seen[0][0].mean(dim=(1, 2)).numpy()
    np.testing.assert_allclose(got, want, atol=2 / 255 / 0.224)  # JPEG may move a flat colour by a level or two
    t = tmp_path / "satellite_1_2.png"
    cv2.imwrite(str(t), np.full((64, 64, 3), bgr, np.uint8))
    seen.clear()
    enc.encode_tiles([t])
    assert tuple(seen[0].shape) == (1, 3, 384, 384)
    np.testing.assert_allclose(seen[0][0].mean(dim=(1, 2)).numpy(), want, atol=1e-5)  # PNG: exact
    bad = tmp_path / "bad.pth"
    sd = _ckpt(src)
    sd.pop("model.head.weight")
    torch.save(sd, bad)
    with pytest.raises(SlicecliError, match="bad.pth: checkpoint does not fit.*model.head.weight"):
        Sample4GeoEncoder(bad, model_factory=TinyNet, device="cpu")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(SlicecliError, match="junk.pth: cannot load checkpoint"):
        Sample4GeoEncoder(tmp_path / "junk.pth", model_factory=TinyNet, device="cpu")


def test_sample4geo_without_timm_says_pip_install(tmp_path, monkeypatch):
    torch = _torch()
    ck = tmp_path / "w.pth"
    torch.save({"logit_scale": torch.tensor(1.0)}, ck)
    monkeypatch.setitem(sys.modules, "timm", None)  # import timm -> ImportError
    with pytest.raises(SlicecliError, match="pip install timm"):
        make_encoder("sample4geo", weights=ck)
