"""CCVPENet: the project's CCVPE-style slice-pose network (``--estimator ccvpe``; SPEC 5.5;
Slice-Loc paper, "Supervision for Training").

Inputs: a batch of perspective slices ``(B, 3, s, s)`` and, per slice, the aerial tile already
rotated so that the slice looks along a fixed azimuth (the paper's reference rotation, see
:mod:`slicecli.learned.ccvpe.data`) and resized to ``(B, 3, T, T)``; both ImageNet-normalised RGB.

Architecture (widths, resolutions, levels and bins are configuration):

1. two encoders of the same family (EfficientNet-B0-like MBConv stacks: a small pure-torch
   version for ``tiny``, efficientnet-pytorch's B0 pyramid (:mod:`slicecli.learned.backbones`)
   for the EfficientNet config, CLI name ``paper``), one for the slice
   and one for the tile (no weight sharing: the two views look nothing alike);
2. per matching level ``l`` (an encoder stage): the slice feature map is global-average pooled
   and projected to a descriptor ``g_l (D_l,)``; the tile feature map is projected to
   ``K = orientation_bins`` descriptors per location ``a_l (K, D_l, h_l, w_l)``, one per
   orientation bin (bin ``k``: "the slice looks along azimuth ``360 k / K`` from here");
   the matching volume is the cosine similarity ``m_l = <a_l, g_l> (K, h_l, w_l)``;
3. a U-Net-like decoder from the coarsest level up, concatenating tile features and matching
   volumes at every level, then upsampling to ``out_size x out_size``;
4. heads: ``heatmap (B, H, W)`` location logits and ``orientation (B, 2, H, W)`` = (cos, sin)
   of the slice's viewing azimuth in the rotated tile frame (unnormalised; normalise to read);
   with ``no_match`` (config ``tiny-match``) also ``no_match (B,)``: the logit of one extra
   bin of the heatmap's softmax, "the slice's location is not in this tile" (an MLP on the
   coarse decoder features' mean and max and each matching volume's max), trained on hard
   negatives (:mod:`slicecli.learned.ccvpe.train`).

Readout (:func:`decode`): location = heatmap argmax (output px), orientation = the field there,
score = the softmax peak; :func:`no_match_probability`: the extra bin's share of the softmax
over ``H W + 1`` bins.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import torch
import torch.nn as nn
import torch.nn.functional as F

from slicecli.errors import SlicecliError
from slicecli.learned.backbones import EfficientNetPyramid


@dataclass(frozen=True)
class CCVPEConf:
    """Network shape. Sizes in px; ``levels``: encoder stages (0-based) used for matching,
    finest first; ``descriptor_dim``: D per level; ``widths``/``depths``: the tiny backbone's
    stage widths and MBConv block counts (stage ``j`` has stride ``2 ** (j + 1)``)."""

    name: str = "tiny"
    backbone: str = "tiny"  # tiny (pure torch) | efficientnet_b0 (efficientnet-pytorch)
    pretrained: bool = False  # ImageNet weights (downloaded at build time: not on these machines)
    tile_size: int = 128  # network input tile side (the tile is resized to it)
    slice_size: int = 64  # slice side (make_slices renders at this size)
    out_size: int = 128  # heatmap / orientation field side
    widths: tuple = (16, 24, 40, 64)
    depths: tuple = (1, 2, 2, 2)
    expand: int = 4
    levels: tuple = (1, 2, 3)
    descriptor_dim: int = 32
    orientation_bins: int = 8
    decoder_width: int = 32
    norm: str = "group"  # group | batch: normalisation of the tiny backbone and the decoder
    # ground view: one perspective slice (s x s, Slice-Loc) or the whole equirectangular
    # panorama resized to s x 2s (CCVPE proper, the single-shot learned baseline)
    ground: str = "slice"
    # azimuth sectors the ground descriptor keeps: 1 = global average pool (a 90-deg slice);
    # > 1 pools each of that many column bands and concatenates them, so a 360-deg panorama's
    # descriptor still says which way each part of the view looks (CCVPE keeps the layout)
    ground_cols: int = 1
    # an explicit "no location in this tile" output (one extra softmax bin, see the module doc)
    no_match: bool = False

    def __post_init__(self):
        for k in ("widths", "depths", "levels"):
            object.__setattr__(self, k, tuple(int(v) for v in getattr(self, k)))
        if self.norm not in ("group", "batch"):
            raise SlicecliError(f"slice net: norm must be group or batch, got {self.norm!r}")
        if self.ground not in ("slice", "panorama"):
            raise SlicecliError(f"slice net: ground must be slice or panorama, got {self.ground!r}")
        if self.ground_cols < 1:
            raise SlicecliError(f"slice net: ground_cols must be >= 1, got {self.ground_cols}")
        if self.backbone not in ("tiny", "efficientnet_b0"):
            raise SlicecliError(f"slice net: backbone must be tiny or efficientnet_b0, got {self.backbone!r}")
        n_stages = len(self.widths) if self.backbone == "tiny" else 5
        if self.backbone == "tiny" and len(self.depths) != len(self.widths):
            raise SlicecliError("slice net: widths and depths must have the same length")
        if not self.levels or any(not 0 <= l < n_stages for l in self.levels) or list(self.levels) != sorted(set(self.levels)):
            raise SlicecliError(f"slice net: levels must be increasing stage indices in 0..{n_stages - 1}, got {self.levels}")
        coarsest = 2 ** (self.levels[-1] + 1)
        if self.tile_size % coarsest:
            raise SlicecliError(f"slice net: tile_size {self.tile_size} must be a multiple of {coarsest} (coarsest stride)")
        for k in ("tile_size", "slice_size", "out_size", "descriptor_dim", "orientation_bins", "decoder_width"):
            if getattr(self, k) < 1:
                raise SlicecliError(f"slice net: {k} must be >= 1")
        if self.slice_size < 2 ** (self.levels[-1] + 1):
            raise SlicecliError(f"slice net: slice_size {self.slice_size} is smaller than the coarsest stride")

    @classmethod
    def from_dict(cls, d: dict | None) -> "CCVPEConf":
        from slicecli.config import check_keys

        return cls(**check_keys(cls, d, "slice net"))

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


# Named configs (CLI ``--config``; the name is stored in checkpoints).
TINY = CCVPEConf()
# the EfficientNet config (CLI and checkpoint name ``paper``: the sizes of the public Slice-Loc /
# CCVPE models): EfficientNet-B0 on both views, 512 x 512 slices and tiles, a 512 x 512
# heatmap, 16 orientation bins at 4 levels
EFFICIENTNET_512 = CCVPEConf(name="paper", backbone="efficientnet_b0", pretrained=False, tile_size=512,
                             slice_size=512, out_size=512, levels=(1, 2, 3, 4), descriptor_dim=64,
                             orientation_bins=16, decoder_width=64)
# the single-shot learned baseline (CCVPE proper): the tiny net on the whole panorama
# (64 x 128 px), the ground descriptor keeping 8 azimuth sectors
TINY_PANO = CCVPEConf(name="tiny-pano", ground="panorama", ground_cols=8)
# the tiny net with the no-match bin (sample_data/models/slice_match.md)
TINY_MATCH = CCVPEConf(name="tiny-match", no_match=True)
WHAT = "slice net"  # the family's name in error messages (state-dict checks)
CONFIGS = {"tiny": TINY, "paper": EFFICIENTNET_512, "tiny-pano": TINY_PANO, "tiny-match": TINY_MATCH}


def make_conf(name: str, overrides: dict | None = None) -> CCVPEConf:
    """A named config with ``overrides`` (unknown keys are errors)."""
    if name not in CONFIGS:
        raise SlicecliError(f"unknown slice net config {name!r}; known: {', '.join(CONFIGS)}")
    from slicecli.config import check_keys

    return replace(CONFIGS[name], **check_keys(CCVPEConf, overrides, "slice net"))


# --------------------------------------------------------------------------------------------
# encoders
# GroupNorm by default: its train and eval modes compute the same function, so validation
# and inference see the network the loss trained (BatchNorm's running statistics lag far
# behind on the few hundred small batches a CPU run makes, and early checkpoints are garbage).
_NORM = {"group": lambda c: nn.GroupNorm(math.gcd(8, c), c), "batch": nn.BatchNorm2d}


class MBConv(nn.Module):
    """EfficientNet's inverted residual: 1x1 expand, depthwise kxk, squeeze-excite, 1x1 project.
    (B, cin, H, W) -> (B, cout, H/stride, W/stride); residual when the shape is kept."""

    def __init__(self, cin: int, cout: int, stride: int = 1, expand: int = 4, k: int = 3, norm: str = "batch"):
        super().__init__()
        mid = cin * expand
        N = _NORM[norm]
        self.expand = nn.Sequential(nn.Conv2d(cin, mid, 1, bias=False), N(mid), nn.SiLU()) if expand != 1 else nn.Identity()
        self.dw = nn.Sequential(nn.Conv2d(mid, mid, k, stride, k // 2, groups=mid, bias=False), N(mid), nn.SiLU())
        se = max(1, cin // 4)
        self.se = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(mid, se, 1), nn.SiLU(), nn.Conv2d(se, mid, 1), nn.Sigmoid())
        self.project = nn.Sequential(nn.Conv2d(mid, cout, 1, bias=False), N(cout))
        self.residual = stride == 1 and cin == cout

    def forward(self, x):
        y = self.dw(self.expand(x))
        y = self.project(y * self.se(y))
        return x + y if self.residual else y


class TinyEncoder(nn.Module):
    """Pure-torch MBConv stack: stem (stride 2) then one stage per width, each halving the
    resolution. forward: (B, 3, H, W) -> list of (B, widths[j], H / 2**(j+1), W / 2**(j+1))."""

    def __init__(self, widths, depths, expand, norm: str = "batch"):
        super().__init__()
        self.stem = nn.Sequential(nn.Conv2d(3, widths[0], 3, 2, 1, bias=False), _NORM[norm](widths[0]), nn.SiLU())
        stages, cin = [], widths[0]
        for j, (w, d) in enumerate(zip(widths, depths)):
            blocks = [MBConv(cin, w, 1 if j == 0 else 2, 1 if j == 0 else expand, norm=norm)]
            blocks += [MBConv(w, w, 1, expand, norm=norm) for _ in range(d - 1)]
            stages.append(nn.Sequential(*blocks))
            cin = w
        self.stages = nn.ModuleList(stages)
        self.channels = list(widths)

    def forward(self, x):
        x = self.stem(x)
        out = []
        for s in self.stages:
            x = s(x)
            out.append(x)
        return out


def make_backbone(conf: CCVPEConf):
    """One view's encoder: :class:`TinyEncoder` or the EfficientNet-B0 pyramid."""
    if conf.backbone == "tiny":
        return TinyEncoder(conf.widths, conf.depths, conf.expand, conf.norm)
    return EfficientNetPyramid(conf.pretrained)


# --------------------------------------------------------------------------------------------
def conv_block(cin, cout, norm="batch"):
    N = _NORM[norm]
    return nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1, bias=False), N(cout), nn.SiLU(),
                         nn.Conv2d(cout, cout, 3, 1, 1, bias=False), N(cout), nn.SiLU())


class CCVPENet(nn.Module):
    """forward(slices (B, 3, s, s), tiles (B, 3, T, T)) -> dict:

    * ``heatmap (B, H, W)`` location logits, ``H = W = out_size``;
    * ``orientation (B, 2, H, W)`` (cos, sin) of the viewing azimuth (rotated tile frame);
    * ``matching``: list per level of ``(B, K, h_l, w_l)`` cosine similarities (the InfoNCE logits).
    """

    def __init__(self, conf: CCVPEConf | None = None):
        super().__init__()
        self.conf = conf = conf or CCVPEConf()
        self.slice_encoder = make_backbone(conf)
        self.tile_encoder = make_backbone(conf)
        K, D = conf.orientation_bins, conf.descriptor_dim
        cs, ct = self.slice_encoder.channels, self.tile_encoder.channels
        self.slice_proj = nn.ModuleList(nn.Linear(cs[l] * conf.ground_cols, D) for l in conf.levels)
        self.tile_proj = nn.ModuleList(nn.Conv2d(ct[l], K * D, 1) for l in conf.levels)
        W = conf.decoder_width
        dec, cin = [], 0
        for l in reversed(conf.levels):  # coarsest first
            dec.append(conv_block(cin + ct[l] + K, W, conf.norm))
            cin = W
        self.decoder = nn.ModuleList(dec)
        # from the finest matching level (stride 2**(l0+1)) to stride 1: one x2 stage per octave,
        # halving the width each time (the fine stages dominate the cost: keep them thin)
        up, cin = [], W
        for _ in range(conf.levels[0] + 1):
            cout = max(8, cin // 2)
            up.append(nn.Sequential(nn.Conv2d(cin, cout, 3, 1, 1, bias=False), _NORM[conf.norm](cout), nn.SiLU()))
            cin = cout
        self.up = nn.ModuleList(up)
        self.head_heatmap = nn.Conv2d(cin, 1, 3, 1, 1)
        self.head_orientation = nn.Conv2d(cin, 2, 3, 1, 1)
        if conf.no_match:
            self.head_match = nn.Sequential(nn.Linear(2 * W + len(conf.levels), W), nn.SiLU(), nn.Linear(W, 1))
            # start near "even odds" against a flat heatmap (logsumexp of H W zero logits)
            nn.init.constant_(self.head_match[-1].bias, 2.0 * math.log(conf.out_size))

    def ground_descriptor(self, f, j):
        """(B, C, h, w) ground features of level ``j`` -> (B, D) unit descriptor."""
        if self.conf.ground_cols == 1:
            g = f.mean(dim=(2, 3))
        else:
            g = F.adaptive_avg_pool2d(f, (1, self.conf.ground_cols)).flatten(1)
        return F.normalize(self.slice_proj[j](g), dim=1)

    def forward(self, slices, tiles):
        """slices: (B, 3, s, s) slices, or (B, 3, s, 2s) panoramas when ``conf.ground`` is
        ``panorama``; tiles (B, 3, T, T)."""
        conf = self.conf
        K, D = conf.orientation_bins, conf.descriptor_dim
        fs = self.slice_encoder(slices)
        ft = self.tile_encoder(tiles)
        matching = []
        for j, l in enumerate(conf.levels):
            g = self.ground_descriptor(fs[l], j)  # (B, D)
            a = self.tile_proj[j](ft[l])
            B, _, h, w = a.shape
            a = F.normalize(a.view(B, K, D, h, w), dim=2)
            matching.append(torch.einsum("bkdhw,bd->bkhw", a, g))
        x = None
        for j, l in enumerate(reversed(conf.levels)):
            m = matching[len(conf.levels) - 1 - j]
            parts = [ft[l], m]
            if x is not None:
                x = F.interpolate(x, size=m.shape[-2:], mode="bilinear", align_corners=False)
                parts.insert(0, x)
            x = self.decoder[j](torch.cat(parts, dim=1))
        extra = {}
        if conf.no_match:
            pooled = [x.mean(dim=(2, 3)), x.amax(dim=(2, 3))] + [m.flatten(1).amax(dim=1, keepdim=True) for m in matching]
            extra["no_match"] = self.head_match(torch.cat(pooled, dim=1))[:, 0]
        for blk in self.up:
            x = blk(F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False))
        if x.shape[-1] != conf.out_size:
            x = F.interpolate(x, size=(conf.out_size, conf.out_size), mode="bilinear", align_corners=False)
        return {"heatmap": self.head_heatmap(x)[:, 0], "orientation": self.head_orientation(x), "matching": matching,
                **extra}


class CCVPEGraph(nn.Module):
    """The forward of ``net`` with the outputs :func:`decode` and :func:`no_match_probability`
    read, as a tuple (what the ONNX export traces; ``mode=onnx`` of the estimator): ``(slices,
    tiles) -> (heatmap, orientation[, no_match])``, the batch symbolic."""

    inputs = ("slices", "tiles")

    def __init__(self, net: CCVPENet):
        super().__init__()
        self.net = net
        self.outputs = ("heatmap", "orientation") + (("no_match",) if net.conf.no_match else ())
        self.dynamic_axes = {k: {0: "batch"} for k in self.inputs + self.outputs}

    def forward(self, slices, tiles):
        out = self.net(slices, tiles)
        return tuple(out[k] for k in self.outputs)

    def example(self):
        """Seeded inputs of the config's sizes, one pair (the graph's sizes but the batch are fixed)."""
        c = self.net.conf
        g = torch.Generator().manual_seed(0)
        w = 2 * c.slice_size if c.ground == "panorama" else c.slice_size
        return torch.randn(1, 3, c.slice_size, w, generator=g), torch.randn(1, 3, c.tile_size, c.tile_size, generator=g)


def joint_log_softmax(out: dict):
    """(B, H W + 1) log-probabilities over the heatmap cells (row-major) and, last, the no-match
    bin of a ``no_match`` network's outputs."""
    hm = out["heatmap"]
    return F.log_softmax(torch.cat([hm.reshape(hm.shape[0], -1), out["no_match"][:, None]], dim=1), dim=1)


def no_match_probability(out: dict):
    """(B,) probability of "no location in this tile" (the extra bin's softmax share); zeros for
    a network without the bin."""
    if "no_match" not in out:
        return torch.zeros(out["heatmap"].shape[0], dtype=out["heatmap"].dtype, device=out["heatmap"].device)
    return joint_log_softmax(out)[:, -1].exp()


def decode(out: dict):
    """Read poses off the network outputs.

    Returns ``(xy (B, 2) output px as (col, row), azimuth (B,) deg in [0, 360) clockwise from
    north in the rotated tile frame, score (B,) softmax peak in (0, 1])``, torch tensors.
    """
    hm = out["heatmap"]
    B, H, W = hm.shape
    flat = hm.reshape(B, -1)
    prob = torch.softmax(flat, dim=1)
    score, idx = prob.max(dim=1)
    r, c = idx // W, idx % W
    ori = out["orientation"][torch.arange(B), :, r, c]  # (B, 2)
    az = torch.rad2deg(torch.atan2(ori[:, 1], ori[:, 0])) % 360.0
    return torch.stack([c, r], dim=1).to(hm.dtype), az, score


def ccvpe_conf_of(obj: dict, config=None):
    """The CCVPEConf of a checkpoint: ``config`` (a name, a dict or a CCVPEConf) wins, else the
    checkpoint's own ``config['model']``; None when neither says."""
    if isinstance(config, CCVPEConf):
        return config
    if isinstance(config, str):
        return make_conf(config)
    if isinstance(config, dict):
        return CCVPEConf.from_dict(config)
    c = obj.get("config")
    if isinstance(c, dict) and isinstance(c.get("model"), dict):
        return CCVPEConf.from_dict(c["model"])
    return None


def load_ccvpe(path, config=None, map_location="cpu"):
    """(CCVPENet in eval mode, the checkpoint dict) from ``path`` (strict key and shape check).

    config: needed for plain state_dicts (``tiny``, ``paper``, a dict or a CCVPEConf); a
    project checkpoint carries its own.
    """
    from slicecli.learned.checkpoint import extract_state_dict, load_state_dict_strict, read_checkpoint

    obj = read_checkpoint(path, map_location)
    try:
        conf = ccvpe_conf_of(obj, config)
    except SlicecliError as exc:
        raise SlicecliError(f"bad config in checkpoint: {exc}", path=path) from None
    if conf is None:
        raise SlicecliError("checkpoint has no config (a plain state_dict): give the one it was trained with, "
                            "e.g. --estimator-set config=tiny", path=path)
    sd = extract_state_dict(obj, path)
    model = load_state_dict_strict(CCVPENet(conf), sd, path, WHAT)
    model.eval()
    return model, obj


__all__ = ["CCVPEConf", "CONFIGS", "TINY", "EFFICIENTNET_512", "TINY_PANO", "TINY_MATCH", "make_conf", "CCVPENet",
           "decode", "joint_log_softmax", "no_match_probability",
           "MBConv", "TinyEncoder", "make_backbone", "ccvpe_conf_of", "load_ccvpe", "WHAT"]
