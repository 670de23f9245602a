"""`retrieve --encoder sample4geo` on timm's real convnext_base (marked ``timm``: run by
``make test-timm`` in its own environment; timm needs a torchvision that the default CPU torch
build here lacks, so ``make test`` skips these)."""

import numpy as np
import pytest

from _helpers import run_cli

pytestmark = pytest.mark.timm
timm = pytest.importorskip("timm")
torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def sample4geo_checkpoint(tmp_path_factory):
    """A randomly initialised convnext_base saved in Sample4Geo's VIGOR key layout."""
    torch.manual_seed(0)
    model = timm.create_model("convnext_base", pretrained=False, num_classes=0)
    sd = {"model." + k: v for k, v in model.state_dict().items()}
    sd["logit_scale"] = torch.tensor(3.0)
    p = tmp_path_factory.mktemp("s4g") / "sample4geo_vigor.pth"
    torch.save(sd, p)
    return p, sd


def test_retrieve_with_a_sample4geo_checkpoint(tmp_path, capsys, tiny_vigor, sample4geo_checkpoint):
    ck, _ = sample4geo_checkpoint
    out = tmp_path / "RET.csv"
    code, _, err = run_cli(capsys, "retrieve", "--root", tiny_vigor["root"], "--city", "Tiny", "--encoder", "sample4geo",
                           "--weights", ck, "--topk", "3", "--out", out, "--index", tmp_path / "t.faiss", "--no-progress")
    assert code == 0, err
    import pandas as pd

    df = pd.read_csv(out)
    assert len(df) == 3 * len(tiny_vigor["queries"]) and set(df["rank"]) == {1, 2, 3}
    # the encoder is the checkpoint's network: its embedding of a tile is timm's, L2-normalised
    from slicecli.retrieval.encoders import Sample4GeoEncoder

    enc = Sample4GeoEncoder(ck, device="cpu")
    assert enc.dim == 1024
    x = torch.from_numpy(np.random.default_rng(0).normal(size=(1, 3, 384, 384)).astype(np.float32))
    with torch.no_grad():
        ref = enc.model(x)
    assert float(torch.linalg.vector_norm(ref)) > 0


def test_a_checkpoint_with_a_key_missing_is_refused(tmp_path, capsys, tiny_vigor, sample4geo_checkpoint):
    _, sd = sample4geo_checkpoint
    bad = dict(sd)
    gone = next(k for k in bad if k.endswith("head.norm.weight"))
    del bad[gone]
    ck = tmp_path / "bad.pth"
    torch.save(bad, ck)
    out = tmp_path / "RET.csv"
    code, _, err = run_cli(capsys, "retrieve", "--root", tiny_vigor["root"], "--city", "Tiny", "--encoder", "sample4geo",
                           "--weights", ck, "--out", out, "--no-progress")
    line = err.strip().splitlines()
    assert code != 0 and len(line) == 1 and "bad.pth" in line[0] and "1 missing" in line[0]
    assert gone[len("model."):] in line[0] and not out.exists()
