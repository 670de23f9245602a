"""The learned retrieval encoder: network, loss, batches, checkpoints, `train retrieval` and
`retrieve --encoder learned` on the committed sample, and the shipped model's card."""
import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

torch = pytest.importorskip("torch")

from _helpers import run_cli  # noqa: E402
from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.learned.runtime import imagenet_tensor  # noqa: E402
from slicecli.retrieval import batches, net, train  # noqa: E402
from slicecli.retrieval.imageio import read_rgb, resize_rgb  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
ROOT = REPO / "sample_data" / "vigor_synth"
# a very small network: the tests check plumbing, not accuracy
SMALL = {"pano_size": [32, 64], "tile_size": 32, "widths": [8, 16], "depths": [1, 1], "groups": 4, "dim": 16}
SETS = [a for k, v in SMALL.items() for a in ("--set", f"{k}={json.dumps(v)}")]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _model(**kw):
    torch.manual_seed(0)
    return net.make_model(net.make_conf("tiny", {**SMALL, **kw}))


def _batch(conf, n=4, seed=0):
    rng = np.random.default_rng(seed)
    H, W = conf.pano_size
    return (rng.integers(0, 255, (n, H, W, 3), dtype=np.uint8),
            rng.integers(0, 255, (n, conf.tile_size, conf.tile_size, 3), dtype=np.uint8))


def test_shapes_unit_norm_and_gradients_reach_every_parameter():
    m = _model()
    P, T = _batch(m.conf)
    q, t = m(imagenet_tensor(P)), m(imagenet_tensor(T))
    assert q.shape == (4, 16) and t.shape == (4, 16)
    assert torch.allclose(q.norm(dim=1), torch.ones(4), atol=1e-5)
    loss = train.symmetric_infonce(q, t, m.logit_scale, 0.1)
    loss.backward()
    for name, p in m.named_parameters():
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, name
    assert math.isclose(float(m.logit_scale.detach()), math.log(1 / 0.07), rel_tol=1e-6)


def test_loss_matches_the_closed_form_on_a_2x2_case():
    # q t^T = [[0.6, 0], [0.8, 1]]; scale 10 -> logits [[6, 0], [8, 10]]
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    t = torch.tensor([[0.6, 0.8], [0.0, 1.0]])
    got = float(train.symmetric_infonce(q, t, torch.tensor(math.log(10.0)), 0.1))
    sp = lambda x: math.log1p(math.exp(-x))  # noqa: E731  -log p of the class ahead by margin x
    # label smoothing 0.1 over 2 classes: weight 0.95 on the target, 0.05 on the other;
    # -log p(other) = margin + sp(margin)
    def row(margin):  # margin = target logit - other logit
        return 0.95 * sp(margin) + 0.05 * (margin + sp(margin))
    q2t = (row(6.0 - 0.0) + row(10.0 - 8.0)) / 2  # rows [6, 0] (target 0), [8, 10] (target 1)
    t2q = (row(6.0 - 8.0) + row(10.0 - 0.0)) / 2  # columns [6, 8] (target 0), [0, 10] (target 1)
    assert abs(got - 0.5 * (q2t + t2q)) < 1e-6


def test_extra_negatives_join_the_query_rows_only_closed_form():
    # the 2x2 case plus one extra tile e = [1, 0]: q e^T = [1, 0]; scale 10 -> query rows
    # [6, 0, 10] (target 0) and [8, 10, 0] (target 1); the tile->query columns stay [6, 8], [0, 10]
    q = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    t = torch.tensor([[0.6, 0.8], [0.0, 1.0]])
    e = torch.tensor([[1.0, 0.0]])
    got = float(train.symmetric_infonce(q, t, torch.tensor(math.log(10.0)), 0.1, extra=e))

    def ce(logits, target, eps=0.1):  # cross-entropy with label smoothing eps over len(logits) classes
        lse = math.log(sum(math.exp(v) for v in logits))
        w = [eps / len(logits) + (1 - eps) * (i == target) for i in range(len(logits))]
        return sum(wi * (lse - v) for wi, v in zip(w, logits))
    q2t = (ce([6.0, 0.0, 10.0], 0) + ce([8.0, 10.0, 0.0], 1)) / 2
    t2q = (ce([6.0, 8.0], 0) + ce([0.0, 10.0], 1)) / 2
    assert abs(got - 0.5 * (q2t + t2q)) < 1e-5
    # no extra (None or empty): the plain loss
    plain = float(train.symmetric_infonce(q, t, torch.tensor(math.log(10.0)), 0.1))
    assert float(train.symmetric_infonce(q, t, torch.tensor(math.log(10.0)), 0.1, extra=e[:0])) == plain


def test_one_step_lowers_the_loss_on_a_fixed_batch():
    m = _model(jitter=0.0)
    P, T = _batch(m.conf, n=6)
    opt = torch.optim.AdamW(m.parameters(), lr=1e-2, weight_decay=0.0)

    def loss():
        m.eval()
        with torch.no_grad():
            return float(train.symmetric_infonce(m(imagenet_tensor(P)), m(imagenet_tensor(T)), m.logit_scale, 0.1))

    before = loss()
    train.train_step(m, opt, P, T, m.conf)
    assert loss() < before


def test_augmentation_keeps_the_pair_consistent():
    """A red mark north of the tile centre and at the panorama's centre column (azimuth 0)
    must stay at the same azimuth in both views after flip / rotation."""
    conf = net.make_conf("tiny", {**SMALL, "jitter": 0.0})
    H, W = conf.pano_size
    T = conf.tile_size
    for seed in range(12):
        pano = np.zeros((H, W, 3), np.uint8)
        tile = np.zeros((T, T, 3), np.uint8)
        pano[:, W // 2 + 3] = 255  # a little east of north: flips are visible
        tile[2, T // 2 + 3] = 255
        p, t = train.augment_pair(pano, tile, conf, np.random.default_rng(seed))
        u = int(np.flatnonzero(p[0, :, 0])[0])
        az_p = 360.0 * (u + 0.5 - W / 2) / W
        r, c = np.argwhere(t[..., 0])[0]
        az_t = math.degrees(math.atan2(c + 0.5 - T / 2, T / 2 - (r + 0.5)))
        assert abs((az_p - az_t + 180) % 360 - 180) < 8.0, (seed, az_p, az_t)


def test_gps_batches_are_neighbours_without_duplicate_positives():
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 1000, (50, 2))
    pos = np.arange(50)
    pos[1] = pos[0]  # two queries with one positive
    b = batches.make_batches(50, 8, np.random.default_rng(1), positives=pos, xy=xy, neighbours=7)
    flat = [i for bb in b for i in bb]
    assert sorted(flat) == list(range(50)) and all(len(bb) >= 2 for bb in b)
    assert all(len({pos[i] for i in bb}) == len(bb) for bb in b)
    spread = np.mean([np.ptp(xy[bb], axis=0).max() for bb in b[:4]])
    rand = batches.make_batches(50, 8, np.random.default_rng(1), positives=pos)
    assert spread < np.mean([np.ptp(xy[bb], axis=0).max() for bb in rand[:4]])


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 40), st.integers(0, 12), st.integers(1, 9), st.integers(0, 2**32 - 1))
def test_gps_neighbours_equal_the_dense_stable_argsort(n, k, block, seed):
    # positions on a coarse grid: equal distances and repeated positions (ties) are common
    xy = np.random.default_rng(seed).integers(0, 4, (n, 2)).astype(np.float64) * 7.5
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    want = np.argsort(d, axis=1, kind="stable")[:, 1:k + 1]
    got = batches.gps_neighbours(xy, k, block=block)
    assert got.dtype == np.int64 and np.array_equal(got, want)


def test_gps_neighbours_refuse_a_missing_position():
    with pytest.raises(SlicecliError, match="not finite"):
        batches.gps_neighbours(np.array([[0.0, 0.0], [np.nan, 1.0], [2.0, 2.0]]), 1)


def test_unknown_setting_and_paper_config_are_one_line_errors():
    with pytest.raises(SlicecliError, match="unknown retrieval setting.*learning_rate"):
        net.make_conf("tiny", {"learning_rate": 1})
    with pytest.raises(SlicecliError, match="not runnable"):
        net.make_model(net.make_conf("paper"))


def test_checkpoint_round_trip_and_strict_loading(tmp_path):
    from slicecli.learned.checkpoint import save_checkpoint
    from slicecli.retrieval.encoders import make_encoder

    m = _model()
    w = tmp_path / "w.pt"
    save_checkpoint(w, m, config={"kind": "retrieval", "model": m.conf.to_dict()}, epoch=0)
    imgs = sorted((ROOT / "SynthA" / "satellite").glob("*.png"))[:3]
    enc = make_encoder("learned", weights=w, progress=False)
    a = enc.encode_tiles(imgs)
    assert a.shape == (3, 16) and a.dtype == np.float32
    assert np.allclose(np.linalg.norm(a, axis=1), 1, atol=1e-5)
    ref = net.embed(m, np.stack([resize_rgb(read_rgb(p), (32, 32)) for p in imgs]))
    assert np.array_equal(a, ref)
    # a DDP-prefixed plain state_dict of the default tiny net loads too
    big = net.make_model(net.make_conf("tiny"))
    torch.save({f"module.{k}": v for k, v in big.state_dict().items()}, tmp_path / "ddp.pt")
    assert make_encoder("learned", weights=tmp_path / "ddp.pt", progress=False).dim == 128
    # wrong files: one line naming the file and the keys
    torch.save({"weight": torch.zeros(3), "bias": torch.zeros(2)}, tmp_path / "random.pt")
    with pytest.raises(SlicecliError) as ei:
        make_encoder("learned", weights=tmp_path / "random.pt")
    msg = str(ei.value)
    assert str(tmp_path / "random.pt") in msg and "missing" in msg and "unexpected" in msg and "\n" not in msg
    slice_ck = REPO / "sample_data" / "models" / "slice_tiny.pt"
    with pytest.raises(SlicecliError) as ei:
        make_encoder("learned", weights=slice_ck)
    assert str(slice_ck) in str(ei.value) and "unexpected" in str(ei.value) and "\n" not in str(ei.value)
    other = _model(dim=8)
    sd = {k: v for k, v in other.state_dict().items()}
    torch.save({"config": {"kind": "retrieval", "model": m.conf.to_dict()}, "state_dict": sd}, tmp_path / "shape.pt")
    with pytest.raises(SlicecliError, match="shape mismatch"):
        make_encoder("learned", weights=tmp_path / "shape.pt")
    # fingerprints differ with the weights
    assert enc.fingerprint() != make_encoder("learned", weights=tmp_path / "ddp.pt").fingerprint()


def _train(capsys, out, *extra):
    return run_cli(capsys, "train", "retrieval", "--root", ROOT, "--city", "SynthA", "--config", "tiny",
                   "--epochs", 1, "--out", out, "--threads", 1, "--no-progress", "--set", "limit=6",
                   "--set", "batch_size=4", *SETS, *extra)


def test_train_cli_then_retrieve_and_index_refusal(capsys, tmp_path):
    w = tmp_path / "w.pt"
    code, _, err = _train(capsys, w)
    assert code == 0, err
    assert "epoch 1/1" in err and "val R@1" in err and "(of 144 tiles)" in err and w.exists()
    ck = torch.load(w, weights_only=True)
    assert set(ck) >= {"config", "state_dict", "epoch", "optimizer", "metrics"}
    assert ck["config"]["kind"] == "retrieval" and ck["config"]["model"]["tile_size"] == 32
    assert ck["metrics"]["val"]["queries"] == 12 and ck["metrics"]["val"]["tiles"] == 144
    # resume to 2 epochs continues at epoch 2
    code, _, err = _train(capsys, w, "--resume", "--epochs", 2, "--val-split", "none")
    assert code == 0, err
    assert "epoch 2/2" in err and "epoch 1/2" not in err and torch.load(w, weights_only=True)["epoch"] == 1
    # retrieve with it; an index built by polar is refused
    out = tmp_path / "ret.csv"
    idx = tmp_path / "t.faiss"
    code, _, err = run_cli(capsys, "retrieve", "--root", ROOT, "--city", "SynthA", "--encoder", "learned",
                           "--weights", w, "--encoder-opt", "threads=1", "--out", out, "--no-progress")
    assert code == 0, err
    assert "encoder learned (dim 16)" in err
    m = json.loads((tmp_path / "ret.metrics.json").read_text())
    assert m["queries"] == 12 and m["tiles"] == 144 and m["fingerprint"].startswith("learned:")
    code, _, err = run_cli(capsys, "retrieve", "--root", ROOT, "--city", "SynthA", "--encoder", "polar",
                           "--index", idx, "--out", out, "--no-progress")
    assert code == 0, err
    code, _, err = run_cli(capsys, "retrieve", "--root", ROOT, "--city", "SynthA", "--encoder", "learned",
                           "--weights", w, "--index", idx, "--out", out, "--no-progress")
    assert code == 2 and "index was built with encoder 'polar" in err and len(err.strip().splitlines()) == 1


def test_same_seed_same_weights_and_bad_settings(capsys, tmp_path):
    sds = []
    for name in ("a.pt", "b.pt"):
        code, _, err = _train(capsys, tmp_path / name, "--val-split", "none", "--set", "limit=4")
        assert code == 0, err
        sds.append(torch.load(tmp_path / name, weights_only=True)["state_dict"])
    assert all(torch.equal(sds[0][k], sds[1][k]) for k in sds[0])
    code, _, err = _train(capsys, tmp_path / "c.pt", "--set", "learning_rate=1")
    assert code == 2 and "unknown retrieval setting(s) learning_rate" in err
    code, _, err = _train(capsys, tmp_path / "c.pt", "--config", "paper")
    assert code == 2 and "not runnable" in err and len(err.strip().splitlines()) == 1

# the shipped models' REFERENCE lines: tests/models/test_reference.py (slicecli.models.reference)


def test_dss_training_with_extras_resumes_bit_identically_and_init_starts_from_weights(capsys, tmp_path):
    # hard negatives mined from the model from epoch 1 on, extra negative tiles, semi-positives
    # kept out: 2 epochs in one go equal 1 epoch then --resume to 2 (mining at epoch 1 sees the
    # checkpoint's model); a wrong resume (other mining, other batches) would change the weights
    dss = ["--set", "dss_start=1", "--set", "dss_range=8", "--set", "dss_select=4", "--set", "dss_extra=2",
           "--set", "exclude_semi=true", "--set", "limit=8", "--val-split", "none"]
    code, _, err = _train(capsys, tmp_path / "a.pt", "--epochs", 2, *dss)
    assert code == 0, err
    assert "mined 8 hard tiles for each of 8 panoramas among 144 tiles" in err
    code, _, err = _train(capsys, tmp_path / "b.pt", *dss)
    assert code == 0, err
    code, _, err = _train(capsys, tmp_path / "b.pt", "--resume", "--epochs", 2, *dss[-2:])
    assert code == 0, err
    a, b = (torch.load(tmp_path / f, weights_only=True)["state_dict"] for f in ("a.pt", "b.pt"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    # scratch (seed 0) and init=a.pt with lr 0: the latter keeps a.pt's weights exactly
    code, _, err = _train(capsys, tmp_path / "c.pt", "--set", f"init={json.dumps(str(tmp_path / 'a.pt'))}",
                          "--set", "lr=0", "--set", "weight_decay=0", *dss)
    assert code == 0, err
    c = torch.load(tmp_path / "c.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], c[k]) for k in a)
    # a checkpoint of another network is refused in one line naming the file
    code, _, err = _train(capsys, tmp_path / "d.pt", "--set", f"init={json.dumps(str(tmp_path / 'a.pt'))}",
                          "--set", "dim=8", *dss)
    assert code == 2 and "a.pt" in err and len(err.strip().splitlines()) == 1


def test_extra_tiles_in_a_process_group_are_refused_before_decoding(capsys, tmp_path, monkeypatch):
    # the extra mined tiles are not sharded over ranks: in a group each rank would add all of
    # them to its share, a different loss than one process; refused before any image is read
    monkeypatch.setattr(train, "world_size", lambda: 2)
    monkeypatch.setattr(train, "build_data", lambda *a, **k: pytest.fail("decoded before the refusal"))
    code, _, err = _train(capsys, tmp_path / "a.pt", "--set", "dss_start=0", "--set", "dss_extra=2",
                          "--val-split", "none")
    assert code == 2 and "dss_extra > 0 trains in one process only" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "a.pt").exists()
