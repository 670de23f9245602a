"""The EfficientNet-B0 inference rewrite: the same function as the trained module."""

import copy

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("efficientnet_pytorch")

from slicecli.learned.backbones import b0_for_inference, efficientnet_b0, efficientnet_features  # noqa: E402


def test_b0_for_inference_is_the_same_function_with_the_batch_norms_folded():
    """Float64, batch norms with non-trivial statistics and affine terms (fresh ones are the
    identity, which would hide a wrong fold): every block output and the head equal the
    module's. Only summation orders and one rounding per folded weight differ: ~1e-15 relative,
    1e-10 bounds it with room. The rewritten net has no batch norm left and its stride-1 convs
    pad themselves (no F.pad copy)."""
    torch.manual_seed(0)
    net = efficientnet_b0().double().eval()
    g = torch.Generator().manual_seed(1)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            n = m.num_features
            m.running_mean.copy_(torch.rand(n, generator=g, dtype=torch.float64) - 0.5)
            m.running_var.copy_(torch.rand(n, generator=g, dtype=torch.float64) + 0.5)
            m.weight.data.copy_(torch.rand(n, generator=g, dtype=torch.float64) + 0.5)
            m.bias.data.copy_(torch.rand(n, generator=g, dtype=torch.float64) - 0.5)
    fast = b0_for_inference(copy.deepcopy(net))
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fast.modules())
    x = torch.randn(2, 3, 64, 96, generator=g, dtype=torch.float64)
    with torch.no_grad():
        head, blocks = efficientnet_features(net, x, keep=True)
        head2, blocks2 = efficientnet_features(fast, x, keep=True)
    assert len(blocks2) == len(blocks) == 16
    for k, (a, b) in enumerate(zip(blocks + [head], blocks2 + [head2])):
        assert a.shape == b.shape, k
        err = ((a - b).abs().max() / a.abs().max()).item()
        assert err < 1e-10, f"block {k}: relative {err:.2e}: the rewrite changed the function"
