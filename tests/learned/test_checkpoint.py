"""Checkpoint round trip and the strict loader (project checkpoints, plain and DDP state_dicts)."""
import pytest

torch = pytest.importorskip("torch")

from learned._small import fixed_batch, small_conf  # noqa: E402
from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.learned.ccvpe.model import CCVPENet, load_ccvpe  # noqa: E402
from slicecli.learned.ccvpe.train import CCVPETrainConf, make_optimizer, train_step  # noqa: E402
from slicecli.learned.checkpoint import save_checkpoint  # noqa: E402


def _trained(conf):
    torch.manual_seed(0)
    net = CCVPENet(conf)
    init = {k: v.clone() for k, v in net.state_dict().items()}
    tc = CCVPETrainConf()
    opt = make_optimizer(net, tc)
    train_step(net, opt, fixed_batch(conf), tc)  # weights off their init
    assert not all(torch.equal(init[k], v) for k, v in net.state_dict().items())
    return net.eval(), opt


def test_round_trip_gives_identical_outputs(tmp_path):
    conf = small_conf()
    net, opt = _trained(conf)
    p = save_checkpoint(tmp_path / "w.pt", net, config={"model": conf.to_dict(), "train": {}}, epoch=3,
                        optimizer=opt, metrics={"val": {"median_err_m": 1.5}})
    assert not list(tmp_path.glob(".*tmp"))  # atomic: no temporary left behind
    back, ckpt = load_ccvpe(p)
    assert ckpt["epoch"] == 3 and ckpt["metrics"]["val"]["median_err_m"] == 1.5 and ckpt["optimizer"]
    assert back.conf == conf and not back.training
    s, t, _, _ = fixed_batch(conf, B=2, seed=3)
    with torch.no_grad():
        a, b = net(s, t), back(s, t)
    assert torch.equal(a["heatmap"], b["heatmap"]) and torch.equal(a["orientation"], b["orientation"])


def test_plain_and_ddp_state_dicts_are_accepted(tmp_path):
    conf = small_conf()
    net, _ = _trained(conf)
    torch.save({"module." + k: v for k, v in net.state_dict().items()}, tmp_path / "ddp.pt")
    torch.save({"state_dict": net.state_dict()}, tmp_path / "wrapped.pt")
    for name in ("ddp.pt", "wrapped.pt"):
        back, _ = load_ccvpe(tmp_path / name, config=conf)
        assert all(torch.equal(back.state_dict()[k], v) for k, v in net.state_dict().items())
    with pytest.raises(SlicecliError, match="ddp.pt.*no config"):
        load_ccvpe(tmp_path / "ddp.pt")


def test_wrong_file_names_missing_unexpected_and_shape_keys(tmp_path):
    conf = small_conf()
    sd = CCVPENet(conf).state_dict()
    sd.pop("head_heatmap.weight")
    sd.pop("head_heatmap.bias")
    sd["extra.layer.weight"] = torch.zeros(3)
    sd["head_orientation.bias"] = torch.zeros(5)
    torch.save(sd, tmp_path / "bad.pt")
    with pytest.raises(SlicecliError) as exc:
        load_ccvpe(tmp_path / "bad.pt", config=conf)
    msg = str(exc.value)
    assert "bad.pt" in msg and "\n" not in msg
    assert "2 missing (head_heatmap.weight, head_heatmap.bias)" in msg
    assert "1 unexpected (extra.layer.weight)" in msg
    assert "head_orientation.bias (5,) vs (2,)" in msg
    # another architecture entirely: counts and the first few keys, not thousands of names
    other = CCVPENet(small_conf(descriptor_dim=4, widths=(8, 8, 16, 24))).state_dict()
    torch.save({"state_dict": other}, tmp_path / "other.pt")
    with pytest.raises(SlicecliError, match=r"shape mismatch.*\(\+\d+\)"):
        load_ccvpe(tmp_path / "other.pt", config=conf)


@pytest.mark.parametrize("content", [b"", b"not a checkpoint", None])
def test_unreadable_files(tmp_path, content):
    p = tmp_path / "x.pt"
    if content is None:
        torch.save([1, 2, 3], p)
        match = "holds a list"
    else:
        p.write_bytes(content)
        match = "not a readable torch checkpoint"
    with pytest.raises(SlicecliError, match=match):
        load_ccvpe(p, config="tiny")
    with pytest.raises(SlicecliError, match="checkpoint not found"):
        load_ccvpe(tmp_path / "missing.pt")


def test_strip_keeps_weights_and_drops_the_optimizer(tmp_path):
    from slicecli.learned.checkpoint import strip_checkpoint

    conf = small_conf()
    net, opt = _trained(conf)
    full = save_checkpoint(tmp_path / "w.pt", net, config={"model": conf.to_dict(), "train": {}}, epoch=0, optimizer=opt)
    small = strip_checkpoint(full, tmp_path / "s.pt")
    assert small.stat().st_size < full.stat().st_size
    back, ck = load_ccvpe(small)
    assert ck["optimizer"] is None and all(torch.equal(back.state_dict()[k], v) for k, v in net.state_dict().items())


def test_strip_with_model_overrides_changes_the_config_only(tmp_path):
    """A shipped derivative (e.g. bev-net searched at another range) must carry the very same
    weights and the changed key; a key the config lacks would be silently ignored at load: an error."""
    from slicecli.learned.checkpoint import strip_checkpoint

    conf = small_conf()
    net, opt = _trained(conf)
    full = save_checkpoint(tmp_path / "w.pt", net, config={"model": conf.to_dict(), "train": {"x": 1}}, epoch=3,
                           optimizer=opt)
    key = "out_size"
    changed = strip_checkpoint(full, tmp_path / "c.pt", model={key: 2 * conf.out_size})
    ck = torch.load(changed, map_location="cpu", weights_only=True)
    assert ck["config"]["model"][key] == 2 * conf.out_size
    assert {k: v for k, v in ck["config"]["model"].items() if k != key} == \
        {k: v for k, v in conf.to_dict().items() if k != key}
    assert ck["config"]["train"] == {"x": 1} and ck["epoch"] == 3 and ck["optimizer"] is None
    assert all(torch.equal(ck["state_dict"][k], v) for k, v in net.state_dict().items())
    with pytest.raises(SlicecliError, match="no key.*range_mm"):
        strip_checkpoint(full, tmp_path / "d.pt", model={"range_mm": 30})
    assert not (tmp_path / "d.pt").exists()
