"""bev-net training: the logits' target indexing against a planted match (both supervisions),
and the refusals (settings a step would divide by or fail on are one-line errors before any data
is read)."""
import pytest

pytest.importorskip("torch")

from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.learned.bevnet import train as bevnet_train  # noqa: E402


def test_a_gpu_device_is_refused_before_training(tmp_path, monkeypatch):
    """Its inputs and search are CPU tensors: on a GPU the first step would fail with a device
    mismatch traceback; the refusal names the device and the fix, and reads no data."""
    monkeypatch.setattr(bevnet_train, "resolve_device", lambda spec=None: "cuda:0")
    with pytest.raises(SlicecliError) as e:
        bevnet_train.main(tmp_path / "no-data", ["C"], "train", "none", tmp_path / "w.pt", device="cuda")
    msg = str(e.value)
    assert "\n" not in msg and "CPU only" in msg and "cuda:0" in msg and "--device cpu" in msg, msg


def test_a_zero_heading_step_is_refused():
    """heading_step_deg divides the prior window into search bins: 0 was a ZeroDivisionError."""
    with pytest.raises(SlicecliError, match="heading_step_deg > 0"):
        bevnet_train.main("unused", ["C"], "train", "none", "w.pt", sets={"heading_step_deg": 0.0})


def _identity_net():
    """bev-net whose two branches are the identity on 3 channels (the body's output zeroed, the
    linear skip the unit matrix): the search then matches the raw inputs."""
    import torch

    from slicecli.learned.bevnet.model import BevNet, BevNetConf

    net = BevNet(BevNetConf(channels=3))
    with torch.no_grad():
        for br in (net.tile_branch, net.bev_branch):
            br.body[-1].weight.zero_()
            br.body[-1].bias.zero_()
            br.skip.weight.copy_(torch.eye(3)[:, :, None, None])
    return net


@pytest.mark.parametrize("supervision", ["camera", "scene"])
def test_a_planted_match_scores_highest_at_the_target_index(supervision):
    """The training logits' indexing (slice_logits): a template cut out of the tile around a known
    camera cell (x != y, an off-centre footprint with both centroid components non-zero, heading
    0 so no rotation is involved) scores highest exactly at the target index: the camera cell, or
    the scene cell = camera + centroid through the scene margin's gather. A swapped x / y, a
    gather shifted the wrong way or a target index of another layout would land elsewhere."""
    import numpy as np
    import torch

    from slicecli.learned.bevnet.data import PanoBev
    from slicecli.learned.bevnet.train import BevNetTrainConf, slice_logits

    rng = np.random.default_rng(3)
    Sc, T = 60, 41
    R = (T - 1) // 2
    tile = rng.normal(size=(3, Sc, Sc))
    tile = (tile / np.linalg.norm(tile, axis=0, keepdims=True)).astype(np.float16)  # unit cells: tile_features keeps them
    mask = np.zeros((T, T), np.float32)
    mask[4:14, 22:33] = 1.0  # ahead (north, rows above the centre) and to the right
    ys, xs = np.nonzero(mask)
    centroid = np.array([xs.mean() - R, ys.mean() - R])
    cam = np.array([37, 24])  # camera cell (x, y)
    tmpl = np.zeros((1, 3, T, T), np.float16)
    tmpl[0] = tile[:, cam[1] - R:cam[1] + R + 1, cam[0] - R:cam[0] + R + 1] * mask  # footprint inside the tile
    pb = PanoBev(templates=tmpl, mask=mask, azimuth=np.array([0.0]), centroid=centroid, tiles=tile[None],
                 cams=cam[None].astype(np.float64))
    conf = BevNetTrainConf(supervision=supervision)
    with torch.no_grad():
        logits, idx, (cands, j_star, anchor, cell, match) = slice_logits(_identity_net().double(), pb, 0, 0.0, conf)
    want = cam + (np.round(centroid).astype(int) if supervision == "scene" else 0)
    assert match[0] and tuple(cell[0]) == tuple(want), (cell, want)
    assert cands[0, j_star[0]] == 0.0
    assert int(idx[0]) == j_star[0] * Sc * Sc + want[1] * Sc + want[0]
    best = int(torch.argmax(logits[0, :-1]))
    assert best == int(idx[0]), (f"the planted match scores highest at cell {divmod(best % (Sc * Sc), Sc)[::-1]} "
                                 f"heading bin {best // (Sc * Sc)}, the target is {tuple(want)} bin {j_star[0]}")
