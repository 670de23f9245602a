"""EfficientNet-B0 on ``efficientnet-pytorch``: the one construction and the feature taps that
the CCVPE family's ``paper`` config (:class:`EfficientNetPyramid`) and the published Slice-Loc
network (:mod:`slicecli.learned.sliceloc.model`) share.

The B0's 16 MBConv blocks end its five stages at blocks 0, 2, 4, 10 and 15 (strides 2, 4, 8, 16,
32 px; 16, 24, 40, 112 and 320 channels: timm's ``features_only`` pyramid of the same net); its
head maps the last block to 1280 channels at stride 32.
"""

from __future__ import annotations

import torch.nn as nn

from slicecli.errors import SlicecliError

B0_STAGE_ENDS = (0, 2, 4, 10, 15)  # block index ending each stage, finest first
B0_STAGE_CHANNELS = (16, 24, 40, 112, 320)
B0_HEAD_CHANNELS = 1280


def efficientnet_b0(what: str = "the Slice-Loc model"):
    """A randomly initialised ``EfficientNet.from_name("efficientnet-b0")`` with fused SiLU
    activations. ``what`` names the model that needs it in the missing-package error."""
    try:
        from efficientnet_pytorch import EfficientNet
    except ImportError as exc:
        raise SlicecliError(f"{what} needs efficientnet-pytorch (pip install 'slicecli[learned]'): {exc}") from None
    # random init: the public code starts from ImageNet weights, which cannot be downloaded here;
    # a released checkpoint overwrites every tensor anyway
    net = EfficientNet.from_name("efficientnet-b0")
    # x * sigmoid(x) as one fused kernel instead of the package's two-op autograd function: the
    # same function (float rounding apart), no parameters, ~10 % of a CPU forward saved
    net._swish = nn.SiLU()
    for block in net._blocks:
        block._swish = nn.SiLU()
    return net


def efficientnet_features(net, x, keep: bool = False):
    """EfficientNet feature extraction: x (B, 3, H, W) -> ``(head (B, 1280, H/32, W/32), blocks)``;
    with ``keep`` ``blocks`` holds every block's output (the public ``extract_features_multiscale``,
    which the PyPI package lacks), else it is empty. Same drop-connect schedule as the package."""
    x = net._swish(net._bn0(net._conv_stem(x)))
    blocks = []
    n = len(net._blocks)
    for idx, block in enumerate(net._blocks):
        rate = net._global_params.drop_connect_rate
        if rate:
            rate *= float(idx) / n
        x = block(x, drop_connect_rate=rate)
        if keep:
            blocks.append(x)
    return net._swish(net._bn1(net._conv_head(x))), blocks


class EfficientNetPyramid(nn.Module):
    """The B0's stage outputs as a feature pyramid: forward (B, 3, H, W) -> list of five
    (B, B0_STAGE_CHANNELS[j], H / 2**(j+1), W / 2**(j+1)). Weights under ``net.`` (state_dict keys)."""

    channels = B0_STAGE_CHANNELS

    def __init__(self, pretrained: bool, what: str = "the ccvpe paper config"):
        super().__init__()
        if pretrained:
            raise SlicecliError("pretrained=true: efficientnet-pytorch downloads ImageNet weights at build time, "
                                "which cannot be done here; start from random weights (pretrained=false) or "
                                "from a checkpoint (--init)")
        self.net = efficientnet_b0(what)
        self.channels = list(self.channels)

    def forward(self, x):
        _, blocks = efficientnet_features(self.net, x, keep=True)
        return [blocks[i] for i in B0_STAGE_ENDS]


class _PixelLinear(nn.Module):
    """A 1 x 1 conv on a (B, C, 1, 1) input (the squeeze-excitation's) as one matrix product: the
    same sums; a convolution primitive costs ~100x more than its arithmetic at that size."""

    def __init__(self, conv):
        super().__init__()
        self.weight = nn.Parameter(conv.weight.detach().flatten(1))
        self.bias = None if conv.bias is None else nn.Parameter(conv.bias.detach())

    def forward(self, x):
        import torch.nn.functional as F

        return F.linear(x.flatten(1), self.weight, self.bias)[:, :, None, None]


def b0_for_inference(net):
    """An eval-mode B0 rewritten in place for inference, the same function up to float rounding:
    every batch norm folded into the conv before it (``w gamma / sqrt(var + eps)``, bias
    ``beta - mean gamma / sqrt(var + eps)``; one pass over the activations less per conv),
    the stride-1 'same' convs' explicit ``F.pad`` copy replaced by the conv's own zero padding
    (odd kernels: the same ``(k - 1) / 2`` zeros each side), the squeeze-excitation's 1 x 1 convs
    on 1 x 1 maps as matrix products, and in-place SiLU (inference only: autograd needs the
    input). Returns net."""
    import torch
    from torch.nn.utils.fusion import fuse_conv_bn_weights

    def fold(conv, bn):
        w, b = fuse_conv_bn_weights(conv.weight, conv.bias, bn.running_mean, bn.running_var, bn.eps, bn.weight, bn.bias)
        k, s = conv.kernel_size, tuple(conv.stride)
        if s == (1, 1) and k[0] % 2 and k[1] % 2 and tuple(conv.dilation) == (1, 1):
            conv = nn.Conv2d(conv.in_channels, conv.out_channels, k, 1, (k[0] // 2, k[1] // 2),
                             groups=conv.groups, bias=True)
        conv.weight, conv.bias = nn.Parameter(w.detach()), nn.Parameter(b.detach())
        return conv.to(memory_format=torch.channels_last)

    net.eval()
    with torch.no_grad():
        net._conv_stem, net._bn0 = fold(net._conv_stem, net._bn0), nn.Identity()
        net._conv_head, net._bn1 = fold(net._conv_head, net._bn1), nn.Identity()
        for blk in net._blocks:
            if blk._block_args.expand_ratio != 1:
                blk._expand_conv, blk._bn0 = fold(blk._expand_conv, blk._bn0), nn.Identity()
            blk._depthwise_conv, blk._bn1 = fold(blk._depthwise_conv, blk._bn1), nn.Identity()
            blk._project_conv, blk._bn2 = fold(blk._project_conv, blk._bn2), nn.Identity()
            blk._swish = nn.SiLU(inplace=True)
            if blk.has_se:
                blk._se_reduce, blk._se_expand = _PixelLinear(blk._se_reduce), _PixelLinear(blk._se_expand)
    net._swish = nn.SiLU(inplace=True)
    return net
