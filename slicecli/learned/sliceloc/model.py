"""The published Slice-Loc network (``CVM_Slice_Loc`` of the public code), on ``efficientnet-pytorch``.

Same parameter names and shapes as the public model (818 tensors), so its released checkpoints
load with a strict key check (:func:`load_sliceloc`). Inputs: ``grd (B, 3, 512, 512)`` (one
perspective slice per row) and ``sat (B, 3, 512, 512)`` (the aerial tile rotated so that the slice
looks east, see :mod:`slicecli.learned.sliceloc.data`), both ImageNet-normalised RGB.

Architecture (facts of the public model):

* two EfficientNet-B0 encoders (``grd_efficientnet``, ``sat_efficientnet``; no weight sharing;
  :mod:`slicecli.learned.backbones`);
* six ground descriptors from the ``(1280, 16, 16)`` ground feature map: a 1x1 conv to ``c_l``
  channels (16, 8, 4, 2, 1, 1), then a 1x1 conv across the 16 feature rows; the descriptor is the
  flattened ``(16 columns, c_l)`` map, length 256, 128, 64, 32, 16, 16;
* the aerial descriptor map ``(2048, 8, 8)``: one linear layer on each 2 x 2 cell of the
  ``(1280, 16, 16)`` aerial feature map;
* at each of six levels, 16 orientation-bin cosine similarities between the ground descriptor
  ``g`` (length L) and the channel windows ``[step * k, step * k + L) mod C`` of the aerial map
  (k = 0..15; steps 128, 64, 32, 16, 8, 8); the location decoder takes their maximum, the
  orientation decoder the 16 coarsest ones;
* outputs ``(logits (B, 512*512), heatmap (B, 1, 512, 512) softmax, ori (B, 2, 512, 512) unit
  (cos, sin) field, scores_1 .. scores_6 (B, 16, h_l, w_l))``, in the public forward's order.

The public forward rolls the whole aerial map 16 times per level and slices 64 cells one at a
time; here each level is two batched matrix products and the cells one ``unfold``: the same
numbers up to float rounding (summation order), several times less memory traffic.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from slicecli.learned.backbones import B0_STAGE_ENDS, efficientnet_b0, efficientnet_features
from slicecli.learned.runtime import resolve_device

SIZE = 512  # input side of both views and of the output fields (px)
N_BINS = 16  # orientation bins of every matching level
GROUND_CHANNELS = (16, 8, 4, 2, 1, 1)  # c_l of the six ground descriptor heads
WINDOW_STEPS = (128, 64, 32, 16, 8, 8)  # channel step between two bins' windows, per level
SAT_BLOCKS = tuple(reversed(B0_STAGE_ENDS))  # (15, 10, 4, 2, 0): B0 stage ends fed to the decoders, coarse first
N_TENSORS = 818  # state_dict entries of the public model
WHAT = "published Slice-Loc model (CVM_Slice_Loc)"  # the network's name in state-dict errors


class _RowsToChannels(nn.Module):
    """(B, C, H, W) -> (B, H, W, C): the next 1x1 conv then mixes the H feature rows."""

    def forward(self, x):
        return x.permute(0, 2, 3, 1).contiguous()


def _ground_head(c: int) -> nn.Sequential:
    # indices 0 and 2 carry the weights: the public key names are ``...descriptorN.{0,2}.*``
    return nn.Sequential(nn.Conv2d(1280, c, 1), _RowsToChannels(), nn.Conv2d(16, 1, 1), nn.Flatten(start_dim=1))


def _double_conv(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(cout, cout, 3, padding=1))


def window_cosine(g, sat, step: int, bins: int = N_BINS):
    """Orientation-bin matching scores of one level.

    g: (B, L) ground descriptor; sat: (B, C, h, w) aerial map, ``L <= C``. Bin ``k`` compares
    ``g`` with the aerial channels ``(step * k + j) mod C``, ``j = 0..L-1`` (the public code's
    ``roll(-step k)[:, :L]``), by cosine similarity at every cell. Returns (B, bins, h, w).
    """
    B, L = g.shape
    C, h, w = sat.shape[1:]
    if L > C:
        raise ValueError(f"ground descriptor ({L}) longer than the aerial map's channels ({C})")
    idx = (step * torch.arange(bins, device=g.device)[:, None] + torch.arange(L, device=g.device)) % C  # (bins, L)
    # bin k's window as a (C,) weight vector: g scattered into its channels, zeros elsewhere
    wg = g.new_zeros(B, bins, C).scatter_(2, idx.expand(B, bins, L), g[:, None, :].expand(B, bins, L))
    mask = g.new_zeros(bins, C).scatter_(1, idx, 1.0)
    flat = sat.reshape(B, C, h * w)
    num = torch.matmul(wg, flat)  # (B, bins, h w)
    den = torch.matmul(mask, flat * flat).sqrt_() * torch.linalg.vector_norm(g, dim=1)[:, None, None]
    return (num / den).reshape(B, bins, h, w)


class SliceLocNet(nn.Module):
    """The public ``CVM_Slice_Loc`` (parameter names and shapes kept; see the module doc)."""

    def __init__(self):
        super().__init__()
        self.grd_efficientnet = efficientnet_b0()
        for k, c in enumerate(GROUND_CHANNELS, 1):
            setattr(self, f"grd_feature_to_descriptor{k}", _ground_head(c))
        self.sat_efficientnet = efficientnet_b0()
        self.sat_feature_to_descriptors = nn.Sequential(nn.Flatten(start_dim=1), nn.Linear(1280 * 2 * 2, 2048))
        # location decoder: every level sees its matching maximum (+1 channel)
        self.deconv6, self.conv6 = nn.ConvTranspose2d(2048 + 1, 1024, 2, 2), _double_conv(1024 + 320, 512)
        self.deconv5, self.conv5 = nn.ConvTranspose2d(512 + 1, 256, 2, 2), _double_conv(256 + 112, 256)
        self.deconv4, self.conv4 = nn.ConvTranspose2d(256 + 1, 128, 2, 2), _double_conv(128 + 40, 128)
        self.deconv3, self.conv3 = nn.ConvTranspose2d(128 + 1, 64, 2, 2), _double_conv(64 + 24, 128)
        self.deconv2, self.conv2 = nn.ConvTranspose2d(128 + 1, 32, 2, 2), _double_conv(32 + 16, 32)
        self.deconv1 = nn.ConvTranspose2d(32 + 1, 16, 2, 2)
        self.conv1 = nn.Sequential(nn.Conv2d(16, 16, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(16, 1, 3, padding=1))
        # orientation decoder: the 16 coarsest bins once, then aerial features only
        self.deconv6_ori, self.conv6_ori = nn.ConvTranspose2d(2048 + N_BINS, 1024, 2, 2), _double_conv(1024 + 320, 512)
        self.deconv5_ori, self.conv5_ori = nn.ConvTranspose2d(512, 256, 2, 2), _double_conv(256 + 112, 256)
        self.deconv4_ori, self.conv4_ori = nn.ConvTranspose2d(256, 128, 2, 2), _double_conv(128 + 40, 128)
        self.deconv3_ori, self.conv3_ori = nn.ConvTranspose2d(128, 64, 2, 2), _double_conv(64 + 24, 64)
        self.deconv2_ori, self.conv2_ori = nn.ConvTranspose2d(64, 32, 2, 2), _double_conv(32 + 16, 32)
        self.deconv1_ori = nn.ConvTranspose2d(32, 16, 2, 2)
        self.conv1_ori = nn.Sequential(nn.Conv2d(16, 16, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(16, 2, 3, padding=1))
        self.to(memory_format=torch.channels_last)  # see forward; loading a state_dict keeps it

    def ground_descriptors(self, grd):
        """(B, 3, 512, W) -> six descriptors (B, 16 c_l W/512) (the public heads need 16 feature rows)."""
        f, _ = efficientnet_features(self.grd_efficientnet, grd)
        return [getattr(self, f"grd_feature_to_descriptor{k}")(f) for k in range(1, 7)]

    def aerial_descriptors(self, vol):
        """(B, 1280, 16, 16) -> (B, 2048, 8, 8): the linear layer on each 2 x 2 cell."""
        B, C, H, W = vol.shape
        kh, kw = H // 8, W // 8
        cells = F.unfold(vol, (kh, kw), stride=(kh, kw))  # (B, C kh kw, 64), per cell (C, kh, kw) flattened
        d = self.sat_feature_to_descriptors[1](cells.transpose(1, 2))  # (B, 64, 2048)
        return d.transpose(1, 2).reshape(B, -1, 8, 8)

    def forward(self, grd, sat):
        # channels-last: oneDNN's fast convolution layout on the CPU, and contiguous per-pixel
        # channel reductions (the normalisations); measured 1.6x on a 12-slice CPU forward
        cl = torch.channels_last
        grd, sat = grd.contiguous(memory_format=cl), sat.contiguous(memory_format=cl)
        g = self.ground_descriptors(grd)
        vol, blocks = efficientnet_features(self.sat_efficientnet, sat, keep=True)
        skips = [blocks[i] for i in SAT_BLOCKS]
        a = self.aerial_descriptors(vol)

        scores = []
        x = a
        loc = [(self.deconv6, self.conv6), (self.deconv5, self.conv5), (self.deconv4, self.conv4),
               (self.deconv3, self.conv3), (self.deconv2, self.conv2), (self.deconv1, self.conv1)]
        for lvl, (deconv, conv) in enumerate(loc):
            s = window_cosine(g[lvl], x, WINDOW_STEPS[lvl])
            scores.append(s)
            x = deconv(torch.cat([s.amax(dim=1, keepdim=True), F.normalize(x, p=2, dim=1)], dim=1))
            if lvl < 5:
                x = torch.cat([x, skips[lvl]], dim=1)
            x = conv(x)
        logits = torch.flatten(x, start_dim=1)
        heatmap = torch.softmax(logits, dim=-1).reshape(x.shape)

        y = self.deconv6_ori(torch.cat([scores[0], F.normalize(a, p=2, dim=1)], dim=1))
        ori = [(self.conv6_ori, self.deconv5_ori), (self.conv5_ori, self.deconv4_ori), (self.conv4_ori, self.deconv3_ori),
               (self.conv3_ori, self.deconv2_ori), (self.conv2_ori, self.deconv1_ori)]
        for lvl, (conv, deconv) in enumerate(ori):
            y = deconv(conv(torch.cat([y, skips[lvl]], dim=1)))
        y = F.normalize(self.conv1_ori(y), p=2, dim=1)
        return (logits, heatmap, y, *scores)


def read_out(heatmap, ori):
    """The public read-out: heatmap argmax as (col, row) (first maximum on ties) and the
    orientation field there. heatmap (B, 1, H, W), ori (B, 2, H, W) -> (B, 4) float64 numpy
    ``x, y, cos, sin`` (output px): one row of a public ``Pose3DoF`` array per slice."""
    import numpy as np

    B, _, H, W = heatmap.shape
    flat = heatmap.reshape(B, -1).argmax(dim=1)
    rows, cols = flat // W, flat % W
    cs = ori[torch.arange(B, device=ori.device), :, rows, cols]  # (B, 2)
    out = torch.cat([torch.stack([cols, rows], dim=1).to(cs.dtype), cs], dim=1)
    return out.detach().cpu().double().numpy().astype(np.float64)


def load_sliceloc(path, device=None) -> SliceLocNet:
    """A released (or our trained) Slice-Loc checkpoint -> eval-mode :class:`SliceLocNet`.

    Strict: a file whose keys or shapes differ from the public model raises a one-line
    :class:`SlicecliError` naming the file and the first missing / unexpected / mis-shaped keys
    with their counts (the public script's ``strict=False`` silently loads nothing from a plain
    checkpoint). Plain, DDP (``module.`` keys) and wrapped (``state_dict`` / ``model``) files
    load. device: None = CUDA when available, else the CPU.
    """
    from slicecli.learned.checkpoint import load_state_dict_strict, read_state_dict

    sd = read_state_dict(path)
    net = load_state_dict_strict(SliceLocNet(), sd, path, WHAT)
    device = resolve_device(device)
    return net.to(device).eval()
