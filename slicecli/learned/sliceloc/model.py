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
time; here each level is two batched matrix products and the cells one reshape: the same
numbers up to float rounding (summation order), several times less memory traffic.

:meth:`SliceLocNet.locate` is what the read-out needs of the forward (the heatmap, its argmax and
the orientation there) at 2/3 of its arithmetic: the orientation decoder on the argmax's
receptive field only (:func:`receptive_window`); :func:`inference_copy` folds the encoders'
batch norms. Both are exact up to float rounding (``--estimator-set mode=fast``).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from slicecli.learned.backbones import B0_STAGE_ENDS, b0_for_inference, efficientnet_b0, efficientnet_features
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
        """(B, 1280, H, W) -> (B, 2048, H / 2, W / 2): the linear layer on each 2 x 2 cell (its
        5120 inputs fix the cell; the public 16 x 16 map gives the 8 x 8 aerial map)."""
        B, C, H, W = vol.shape
        # each cell's (C, 2, 2) block flattened, as unfold orders it; written as reshape + permute
        # (the same numbers): ONNX has no im2col, and OpenVINO's converter fails on it
        cells = vol.reshape(B, C, H // 2, 2, W // 2, 2).permute(0, 2, 4, 1, 3, 5).reshape(B, -1, C * 4)
        d = self.sat_feature_to_descriptors[1](cells)  # (B, H W / 4, 2048)
        return d.transpose(1, 2).reshape(B, -1, H // 2, W // 2)

    def encode(self, grd, sat):
        """Both encoders: ``(g, a, skips)``: the six ground descriptors, the aerial map
        (B, 2048, 8, 8) and the five aerial skips, coarse first (B, c, 16 .. 256, 16 .. 256)."""
        return (self.encode_ground(grd), *self.encode_aerial(sat))

    def encode_ground(self, grd):
        """The ground encoder: (B, 3, 512, 512) -> the six descriptors (:meth:`ground_descriptors`)."""
        # channels-last: oneDNN's fast convolution layout on the CPU, and contiguous per-pixel
        # channel reductions (the normalisations); measured 1.6x on a 12-slice CPU forward
        return self.ground_descriptors(grd.contiguous(memory_format=torch.channels_last))

    def encode_aerial(self, sat):
        """The aerial encoder: (B, 3, 512, 512) -> ``(a (B, 2048, 8, 8), skips)``."""
        vol, blocks = efficientnet_features(self.sat_efficientnet, sat.contiguous(memory_format=torch.channels_last),
                                            keep=True)
        return self.aerial_descriptors(vol), [blocks[i] for i in SAT_BLOCKS]

    def location_decoder(self, g, a, skips):
        """-> ``(logits (B, 1, 512, 512), scores)``: the location decoder and the six levels'
        matching scores (B, 16, 8 .. 256, 8 .. 256)."""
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
        return x, scores

    def _orientation_stages(self):
        return [(self.conv6_ori, self.deconv5_ori), (self.conv5_ori, self.deconv4_ori), (self.conv4_ori, self.deconv3_ori),
                (self.conv3_ori, self.deconv2_ori), (self.conv2_ori, self.deconv1_ori)]

    def orientation_field(self, scores1, a, skips):
        """The whole orientation field (B, 2, 512, 512), unit (cos, sin); scores1 (B, 16, 8, 8)."""
        y = self.deconv6_ori(torch.cat([scores1, F.normalize(a, p=2, dim=1)], dim=1))
        for lvl, (conv, deconv) in enumerate(self._orientation_stages()):
            y = deconv(conv(torch.cat([y, skips[lvl]], dim=1)))
        return F.normalize(self.conv1_ori(y), p=2, dim=1)

    def orientation_at(self, scores1, a, skips, rows, cols):
        """The orientation field at one output pixel per slice, (B, 2) unit (cos, sin): the same
        numbers as ``orientation_field(...)[b, :, rows[b], cols[b]]`` (float rounding apart), on
        the receptive field of that pixel only (module doc of :func:`receptive_window`)."""
        B = rows.shape[0]
        o8r, o8c = receptive_window(rows), receptive_window(cols)
        bidx = torch.arange(B, device=rows.device)
        x = torch.cat([scores1, F.normalize(a, p=2, dim=1)], dim=1)
        y = self.deconv6_ori(_window(x, o8r, o8c, WINDOW_8))  # (B, 2064, 5, 5) -> (B, 1024, 10, 10)
        o_r, o_c, n, size = 2 * o8r, 2 * o8c, 2 * WINDOW_8, 2 * a.shape[-1]
        for lvl, (conv, deconv) in enumerate(self._orientation_stages()):
            y = torch.cat([y, _window(skips[lvl], o_r, o_c, n)], dim=1)
            y, o_r, o_c, n = _double_conv_window(conv, y, o_r, o_c, n, size)
            y, o_r, o_c, n, size = deconv(y), 2 * o_r, 2 * o_c, 2 * n, 2 * size
        y, o_r, o_c, n = _double_conv_window(self.conv1_ori, y, o_r, o_c, n, size)
        return F.normalize(y[bidx, :, rows - o_r, cols - o_c], p=2, dim=1)

    def forward(self, grd, sat):
        g, a, skips = self.encode(grd, sat)
        x, scores = self.location_decoder(g, a, skips)
        logits = torch.flatten(x, start_dim=1)
        heatmap = torch.softmax(logits, dim=-1).reshape(x.shape)
        return (logits, heatmap, self.orientation_field(scores[0], a, skips), *scores)

    def locate(self, grd, sat):
        """What the public read-out takes from :meth:`forward`, without the whole orientation
        field: ``(heatmap (B, 1, 512, 512), rows (B,), cols (B,), ori (B, 2))``, the heatmap's
        first maximum (row-major, as :func:`read_out`) and the orientation field there. Equal to
        ``forward`` + :func:`read_out` up to float rounding at ~1/3 of its arithmetic."""
        return self.locate_encoded(self.encode_ground(grd), sat)

    def locate_encoded(self, g, sat):
        """:meth:`locate` with the ground descriptors ``g`` already made (:meth:`encode_ground`
        of the batch's slices; the estimator encodes a query's slices once for all its
        candidate tiles and repeats them): the same numbers as ``locate(grd, sat)``."""
        a, skips = self.encode_aerial(sat)
        x, scores = self.location_decoder(g, a, skips)
        B, _, H, W = x.shape
        logits = torch.flatten(x, start_dim=1)
        heatmap = torch.softmax(logits, dim=-1)
        flat = heatmap.argmax(dim=1)  # the heatmap's, not the logits': the same ties as read_out
        rows, cols = flat // W, flat % W
        return heatmap.reshape(x.shape), rows, cols, self.orientation_at(scores[0], a, skips, rows, cols)


class LocateGraph(nn.Module):
    """:meth:`SliceLocNet.locate` of ``net`` as a module's forward (what the ONNX export traces:
    ``(grd, sat) -> (heatmap, rows, cols, ori)``, every shape but the ground's 512 rows symbolic)."""

    inputs = ("grd", "sat")
    outputs = ("heatmap", "rows", "cols", "ori")
    dynamic_axes = {"grd": {0: "batch", 3: "grd_width"}, "sat": {0: "batch", 2: "sat_height", 3: "sat_width"},
                    "heatmap": {0: "batch", 2: "height", 3: "width"}, "rows": {0: "batch"}, "cols": {0: "batch"},
                    "ori": {0: "batch"}}

    def __init__(self, net: SliceLocNet):
        super().__init__()
        self.net = net

    def forward(self, grd, sat):
        return self.net.locate(grd, sat)

    @staticmethod
    def example():
        """Small seeded inputs to trace on (2 ground feature columns, a 2 x 2 aerial map): the
        graph is the same at 512 x 512, the shapes are symbolic."""
        g = torch.Generator().manual_seed(0)
        return torch.randn(1, 3, SIZE, 64, generator=g), torch.randn(1, 3, 128, 128, generator=g)


class GroundGraph(nn.Module):
    """:meth:`SliceLocNet.encode_ground` as a module's forward, for the ONNX export of the
    grouped path (``mode=onnx``: a query's slices encoded once): ``grd`` -> the six descriptors."""

    inputs = ("grd",)
    outputs = tuple(f"g{k}" for k in range(1, 7))
    dynamic_axes = {"grd": {0: "batch", 3: "grd_width"}, **{f"g{k}": {0: "batch", 1: f"len{k}"} for k in range(1, 7)}}

    def __init__(self, net: SliceLocNet):
        super().__init__()
        self.net = net

    def forward(self, grd):
        return tuple(self.net.encode_ground(grd))

    @staticmethod
    def example():
        return (LocateGraph.example()[0],)


class EncodedGraph(nn.Module):
    """:meth:`SliceLocNet.locate_encoded` as a module's forward (the six descriptors, then the
    tile) for the ONNX export of the grouped path."""

    inputs = tuple(f"g{k}" for k in range(1, 7)) + ("sat",)
    outputs = LocateGraph.outputs
    dynamic_axes = {**{f"g{k}": {0: "batch", 1: f"len{k}"} for k in range(1, 7)},
                    **{k: v for k, v in LocateGraph.dynamic_axes.items() if k != "grd"}}

    def __init__(self, net: SliceLocNet):
        super().__init__()
        self.net = net

    def forward(self, g1, g2, g3, g4, g5, g6, sat):
        return self.net.locate_encoded([g1, g2, g3, g4, g5, g6], sat)

    def example(self):
        grd, sat = LocateGraph.example()
        with torch.no_grad():
            return (*self.net.encode_ground(grd), sat)


WINDOW_8 = 5  # aerial cells (of 8 x 8) whose orientation decoder output reaches one output pixel, per axis


def receptive_window(p):
    """First row (or column) of the 8 x 8 level whose ``WINDOW_8`` cells hold the receptive
    field of output pixel ``p`` (LongTensor, 512 px) in the orientation decoder.

    Each level is a 2 x 2 stride-2 transposed conv (output px q reads input px q // 2 only) and two
    3 x 3 convs (one px of context each). Window origin ``o``, size ``n`` at 8 px: after the level
    at 16 px ``(2 o + 2, 2 n - 4)``, ... at 512 px after ``conv1_ori`` ``(64 o + 126, 64 n - 252)``.
    With ``o = p // 64 - 2`` that window starts at ``64 (p // 64) - 2 <= p`` and, n = 5, ends at
    ``64 (p // 64) + 66 > p``: it holds p. Cells outside the map are zero padding's job
    (:func:`_double_conv_window`).
    """
    return torch.div(p, 64, rounding_mode="floor") - 2


def _window(x, o_r, o_c, n):
    """x (B, C, S, S) -> (B, C, n, n): per slice b the rows o_r[b] .. + n, columns o_c[b] .. + n;
    positions outside the map are clamped (any value: :func:`_double_conv_window` zeroes them)."""
    B, _, S, _ = x.shape
    ar = torch.arange(n, device=x.device)
    r = (o_r[:, None] + ar).clamp_(0, S - 1)
    c = (o_c[:, None] + ar).clamp_(0, S - 1)
    b = torch.arange(B, device=x.device)[:, None, None]
    return x[b, :, r[:, :, None], c[:, None, :]].permute(0, 3, 1, 2)  # (B, n, n, C) -> channels-last (B, C, n, n)


def _inside(o_r, o_c, n, size, like):
    ar = torch.arange(n, device=like.device)
    r = ((o_r[:, None] + ar) >= 0) & ((o_r[:, None] + ar) < size)
    c = ((o_c[:, None] + ar) >= 0) & ((o_c[:, None] + ar) < size)
    return (r[:, :, None] & c[:, None, :])[:, None].to(like.dtype)  # (B, 1, n, n)


def _double_conv_window(seq, y, o_r, o_c, n, size):
    """A conv - ReLU - conv stack (3 x 3, padding 1) on windows: y (B, C, n, n) at rows/cols
    o_r / o_c of a size x size map -> (B, C', n - 4, n - 4) at o + 2. Positions outside the map are
    zeroed before each conv, which then runs without padding: exactly the padded conv's zeros."""
    c1, relu, c2 = seq
    y = F.conv2d(y * _inside(o_r, o_c, n, size, y), c1.weight, c1.bias)
    y = relu(y)
    y = F.conv2d(y * _inside(o_r + 1, o_c + 1, n - 2, size, y), c2.weight, c2.bias)
    return y, o_r + 2, o_c + 2, n - 4


def read_out_at(rows, cols, ori):
    """:func:`read_out` from what :meth:`SliceLocNet.locate` gives: rows, cols (B,), ori (B, 2)
    -> (B, 4) float64 numpy ``x, y, cos, sin`` (output px)."""
    out = torch.cat([torch.stack([cols, rows], dim=1).to(ori.dtype), ori], dim=1)
    return out.detach().cpu().double().numpy()


def read_out(heatmap, ori):
    """The public read-out: heatmap argmax as (col, row) (first maximum on ties) and the
    orientation field there. heatmap (B, 1, H, W), ori (B, 2, H, W) -> (B, 4) float64 numpy
    ``x, y, cos, sin`` (output px): one row of a public ``Pose3DoF`` array per slice."""
    B, _, H, W = heatmap.shape
    flat = heatmap.reshape(B, -1).argmax(dim=1)
    rows, cols = flat // W, flat % W
    return read_out_at(rows, cols, ori[torch.arange(B, device=ori.device), :, rows, cols])


def inference_copy(net: SliceLocNet) -> SliceLocNet:
    """A copy of an eval-mode net for inference only, the same function up to float rounding:
    both encoders' batch norms folded into their convs, in-place SiLU
    (:func:`slicecli.learned.backbones.b0_for_inference`). Its state_dict is no longer the
    public layout (no batch-norm tensors): keep ``net`` for saving."""
    import copy

    fast = copy.deepcopy(net).eval()
    for enc in (fast.grd_efficientnet, fast.sat_efficientnet):
        b0_for_inference(enc)
    return fast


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
