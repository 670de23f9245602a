"""CCVPENet shapes and gradients, configs, the loss terms, one training step, determinism."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from learned._small import fixed_batch, small_conf  # noqa: E402
from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.learned.ccvpe import model as M  # noqa: E402
from slicecli.learned.ccvpe import train as T  # noqa: E402
from slicecli.learned.trainer import set_deterministic  # noqa: E402


def test_mbconv_and_encoder_shapes_and_gradients():
    torch.manual_seed(0)
    blk = M.MBConv(8, 16, stride=2, expand=2)
    x = torch.randn(2, 8, 16, 16, requires_grad=True)
    y = blk(x)
    assert y.shape == (2, 16, 8, 8)
    y.sum().backward()
    assert x.grad is not None and all(p.grad is not None for p in blk.parameters())
    res = M.MBConv(8, 8, stride=1, expand=2)
    assert res.residual and res(torch.randn(2, 8, 5, 5)).shape == (2, 8, 5, 5)
    enc = M.TinyEncoder((8, 8, 16, 16), (1, 2, 1, 1), 2)
    feats = enc(torch.randn(2, 3, 32, 32))
    assert [tuple(f.shape) for f in feats] == [(2, 8, 16, 16), (2, 8, 8, 8), (2, 16, 4, 4), (2, 16, 2, 2)]
    sum(f.sum() for f in feats).backward()
    assert all(p.grad is not None for p in enc.parameters())


@pytest.mark.parametrize("out_size", [32, 24])
def test_slicenet_shapes_and_every_parameter_gets_a_gradient(out_size):
    conf = small_conf(out_size=out_size)
    torch.manual_seed(0)
    net = M.CCVPENet(conf)
    slices, tiles, target, az = fixed_batch(conf, B=3)
    target = target.clamp(0, out_size - 1)
    out = net(slices, tiles)
    assert out["heatmap"].shape == (3, out_size, out_size)
    assert out["orientation"].shape == (3, 2, out_size, out_size)
    assert [tuple(m.shape) for m in out["matching"]] == [(3, 4, 8, 8), (3, 4, 4, 4), (3, 4, 2, 2)]
    assert all(float(m.detach().abs().max()) <= 1.0 + 1e-5 for m in out["matching"])  # cosine similarities
    loss, terms = T.compute_losses(out, target, az, T.CCVPETrainConf(), conf)
    loss.backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing
    assert set(terms) == {"heatmap", "nce", "ori"} and all(np.isfinite(v) for v in terms.values())


def test_decode_reads_argmax_field_and_softmax_peak():
    hm = torch.zeros(2, 5, 7)
    hm[0, 3, 6] = 5.0
    hm[1, 0, 1] = 2.0
    ori = torch.zeros(2, 2, 5, 7)
    a = np.radians([30.0, 250.0])
    ori[0, :, 3, 6] = torch.tensor([np.cos(a[0]), np.sin(a[0])]) * 3  # unnormalised on purpose
    ori[1, :, 0, 1] = torch.tensor([np.cos(a[1]), np.sin(a[1])])
    xy, az, score = M.decode({"heatmap": hm, "orientation": ori})
    assert xy.tolist() == [[6.0, 3.0], [1.0, 0.0]]
    assert np.allclose(az.numpy(), [30.0, 250.0], atol=1e-4)
    assert np.isclose(float(score[0]), np.exp(5) / (np.exp(5) + 34), rtol=1e-5)


def test_configs_and_unknown_keys():
    assert M.CONFIGS["paper"].out_size == 512 and M.CONFIGS["paper"].backbone == "efficientnet_b0"
    assert M.make_conf("tiny", {"orientation_bins": 16}).orientation_bins == 16
    with pytest.raises(SlicecliError, match="unknown slice net setting.*bogus"):
        M.make_conf("tiny", {"bogus": 1})
    with pytest.raises(SlicecliError, match="unknown slice net config"):
        M.make_conf("huge")
    with pytest.raises(SlicecliError, match="multiple of"):
        M.make_conf("tiny", {"tile_size": 100})
    with pytest.raises(SlicecliError, match="unknown train setting"):
        T.split_overrides({"lr": 1e-3, "typo_lr": 1})
    mo, to = T.split_overrides({"lr": 1e-3, "descriptor_dim": 4})
    assert mo == {"descriptor_dim": 4} and to == {"lr": 1e-3}
    c = M.CCVPEConf.from_dict(M.CONFIGS["tiny"].to_dict())
    assert c == M.CONFIGS["tiny"]


def test_paper_config_refuses_imagenet_weights_it_cannot_download():
    with pytest.raises(SlicecliError, match="pretrained=true"):
        M.CCVPENet(M.make_conf("paper", {"pretrained": True}))


def test_gaussian_target_is_normalised_and_peaks_at_target():
    g = T.gaussian_targets(torch.tensor([[3.0, 5.0]]), 8, 10, 1.5)
    assert g.shape == (1, 8, 10) and np.isclose(float(g.sum()), 1.0)
    r, c = divmod(int(g.reshape(-1).argmax()), 10)
    assert (c, r) == (3, 5)


def test_targets_outside_the_grid_are_left_out():
    conf = small_conf()
    torch.manual_seed(0)
    net = M.CCVPENet(conf)
    slices, tiles, target, az = fixed_batch(conf, B=4)
    out = net(slices, tiles)
    out2 = {k: (v[:2] if k != "matching" else [m[:2] for m in v]) for k, v in out.items()}
    l_in, _ = T.compute_losses(out2, target[:2], az[:2], T.CCVPETrainConf(), conf)
    far = target[:2].clone()
    far[1] = torch.tensor([-50.0, 10.0])
    l_one, _ = T.compute_losses(out2, far, az[:2], T.CCVPETrainConf(), conf)
    out1 = {k: (v[:1] if k != "matching" else [m[:1] for m in v]) for k, v in out.items()}
    l_first, _ = T.compute_losses(out1, target[:1], az[:1], T.CCVPETrainConf(), conf)
    l_one, l_first, l_in = (float(v.detach()) for v in (l_one, l_first, l_in))
    assert np.isclose(l_one, l_first, rtol=1e-5) and l_in != l_one


def test_one_training_step_lowers_the_loss_on_a_fixed_batch():
    conf = small_conf()
    set_deterministic(0)
    net = M.CCVPENet(conf)
    tc = T.CCVPETrainConf(lr=1e-3)
    opt = T.make_optimizer(net, tc)
    batch = fixed_batch(conf, B=6)

    def loss_now():
        net.train()  # batch statistics both times: the same function of the weights
        with torch.no_grad():
            return float(T.compute_losses(net(batch[0], batch[1]), batch[2], batch[3], tc, conf)[0])

    before = loss_now()
    T.train_step(net, opt, batch, tc)
    after = loss_now()
    assert after < before


def test_same_seed_same_weights_after_a_step():
    conf = small_conf()
    states = []
    for _ in range(2):
        set_deterministic(7)
        net = M.CCVPENet(conf)
        tc = T.CCVPETrainConf()
        T.train_step(net, T.make_optimizer(net, tc), fixed_batch(conf), tc)
        states.append({k: v.clone() for k, v in net.state_dict().items()})
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])
    set_deterministic(8)
    other = M.CCVPENet(conf).state_dict()
    assert not all(torch.equal(states[0][k], other[k]) for k in other if other[k].is_floating_point())


def test_lr_schedule():
    """Cosine decay from lr to a 5 % floor: lr (0.05 + 0.95 (1 + cos(pi e / E)) / 2)."""
    import math

    tc = T.CCVPETrainConf(lr=2.0, epochs=4)
    for e, f in ((0, 1.0), (1, 0.5 + 0.5 * math.cos(math.pi / 4)), (2, 0.5), (3, 0.5 - 0.5 * math.cos(math.pi / 4)),
                 (4, 0.0)):
        assert T.lr_at(tc, e) == pytest.approx(2.0 * (0.05 + 0.95 * f), rel=1e-12), e


def test_paper_net_on_efficientnet_pytorch():
    """The paper config's backbone is efficientnet-pytorch's B0 (no timm): its pyramid has the
    published channels 16/24/40/112/320 at strides 2..32, and the wiring (4 matching levels at
    strides 4..32, 16 bins, decoder to out_size) trains end to end."""
    pytest.importorskip("efficientnet_pytorch")
    conf = M.make_conf("paper", {"tile_size": 64, "slice_size": 64, "out_size": 64})
    net = M.CCVPENet(conf)
    feats = net.tile_encoder(torch.randn(1, 3, 64, 64))
    assert [(f.shape[1], 64 // f.shape[-1]) for f in feats] == [(16, 2), (24, 4), (40, 8), (112, 16), (320, 32)]
    out = net(torch.randn(2, 3, 64, 64), torch.randn(2, 3, 64, 64))
    assert out["heatmap"].shape == (2, 64, 64) and out["orientation"].shape == (2, 2, 64, 64)
    assert [tuple(m.shape) for m in out["matching"]] == [(2, 16, 16, 16), (2, 16, 8, 8), (2, 16, 4, 4), (2, 16, 2, 2)]
    assert [p.in_features for p in net.slice_proj] == [24, 40, 112, 320]
    assert net.slice_encoder is not net.tile_encoder  # two encoders, no weight sharing
    out["heatmap"].mean().backward()
    assert net.tile_encoder.net._conv_stem.weight.grad is not None
