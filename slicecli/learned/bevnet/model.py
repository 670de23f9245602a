"""BevNet: learned matching features for bev's search (``--estimator bev-net``).

The ``bev`` estimator (:mod:`slicecli.estimators.bev`) projects each slice's ground to a
bird's-eye view (flat ground, known camera height and pitch) and searches every camera cell and
a window of headings by normalised cross-correlation of hand-made features (locally normalised
Lab). BevNet replaces those features by two small CNNs, one per view (no weight sharing: a
projected street view and an aerial image look nothing alike), on the same grid:

* input: bev's own features, the locally normalised Lab channels (3, H, W) at ``res_m`` m per
  cell (the tile resized, the slice's BEV inside its footprint mask);
* a branch: 3x3 convolutions of ``hidden`` channels with the dilations ``dilations`` (default
  ``1, 2, 1``), each followed by a ReLU, then ``conv1x1(hidden, channels)``, plus a linear 1x1
  skip from the input (so a fresh net starts near bev's colour matching); receptive field
  ``1 + 2 sum(dilations)`` cells (11 by default);
* tile features are L2-normalised per cell (``eps`` 0.1: flat regions stay small), template
  features are masked to the footprint; bev's search then makes the rotated template zero-mean
  and unit-norm under its mask, so a score is a cosine-like NCC in [-1, 1].

Two scalars turn scores into the softmax of training and the estimator's no-match probability:
``logit_scale`` (``exp(log_scale)``, init 20) and the "no match" logit (``10 x no_match``, init
12: near the log-sum-exp of noise scores over the ~34,000 searched cells and headings; the
factor 10 lets one optimiser learning rate move it as fast as the network needs):
``p(no match) = exp(b) / (exp(b) + sum exp(scale * score))`` over every searched heading and
cell (:func:`no_match_probability`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from slicecli.errors import SlicecliError

WHAT = "bev-net"


@dataclass(frozen=True)
class BevNetConf:
    """Network and grid (units in the names; the grid is bev's: :class:`~slicecli.estimators.bev.BevConf`)."""

    name: str = "bev-net"
    channels: int = 8  # output feature channels
    hidden: int = 16  # branch width
    dilations: tuple = (1, 2, 1)  # of the branch's 3x3 convolutions (their count is the depth)
    res_m: float = 1.0  # m per cell of the matching grid (training and search)
    range_m: float = 20.0  # BEV radius
    min_range_m: float = 1.0
    norm_sigma_m: float = 3.0  # the input's local normalisation window
    heading_step_deg: float = 15.0  # heading grid of the search (training: the same bins)
    slice_size: int = 256  # slices are cut at this side (px) before the BEV projection

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "BevNetConf":
        from slicecli.config import check_keys

        d = dict(check_keys(cls, d, "bev-net model"))
        if "dilations" in d:  # a JSON list (`--set dilations=[1,2,4]`, a stored checkpoint conf) -> a tuple
            dil = d["dilations"]
            if not isinstance(dil, (list, tuple)) or any(isinstance(v, bool) or not isinstance(v, int) for v in dil):
                raise SlicecliError(f"bev-net: dilations must be a list of integers like [1, 2, 1], got {dil!r}")
            d["dilations"] = tuple(dil)
        conf = cls(**d)
        if (conf.channels < 1 or conf.hidden < 1 or conf.res_m <= 0 or conf.range_m <= conf.min_range_m
                or not conf.heading_step_deg > 0 or not conf.dilations or min(conf.dilations) < 1):
            raise SlicecliError("bev-net: channels, hidden >= 1, res_m > 0, heading_step_deg > 0, "
                                "range_m > min_range_m and dilations one or more integers >= 1")
        return conf

    def bev_conf(self):
        """bev's search on this grid: one level (coarse = fine = ``res_m``), all FFT-searched,
        then bev's heading halvings and sub-cell parabola."""
        from slicecli.estimators.bev import BevConf

        return BevConf(range_m=self.range_m, min_range_m=self.min_range_m, res_m=self.res_m,
                       heading_step_deg=self.heading_step_deg, norm_sigma_m=self.norm_sigma_m, channels="lab",
                       coarse_channels="lab", slice_size=self.slice_size, coarse_factor=1.0, candidates=1)


class Branch(nn.Module):
    """One view's feature CNN: (B, 3, H, W) -> (B, channels, H, W), same size."""

    def __init__(self, hidden: int, channels: int, dilations=(1, 2, 1)):
        super().__init__()
        layers, c_in = [], 3
        for d in dilations:  # padding = dilation keeps the size
            layers += [nn.Conv2d(c_in, hidden, 3, padding=d, dilation=d), nn.ReLU()]
            c_in = hidden
        self.body = nn.Sequential(*layers, nn.Conv2d(hidden, channels, 1))
        self.skip = nn.Conv2d(3, channels, 1, bias=False)

    def forward(self, x):
        return self.body(x) + self.skip(x)


class BevNet(nn.Module):
    """The two branches and the two scalars (module doc)."""

    def __init__(self, conf: BevNetConf):
        super().__init__()
        self.conf = conf
        self.tile_branch = Branch(conf.hidden, conf.channels, conf.dilations)
        self.bev_branch = Branch(conf.hidden, conf.channels, conf.dilations)
        self.log_scale = nn.Parameter(torch.tensor(math.log(20.0)))
        self.no_match = nn.Parameter(torch.tensor(1.2))

    def tile_features(self, x):
        """(B, 3, S, S) locally normalised Lab -> (B, C, S, S), unit norm per cell (soft)."""
        return F.normalize(self.tile_branch(x), dim=1, eps=0.1)

    def template_features(self, x, mask):
        """(B, 3, T, T) locally normalised Lab of BEVs, mask (B or 1, T, T) -> (B, C, T, T), 0 off the mask."""
        return self.bev_branch(x) * mask[:, None]

    def logit_scale(self):
        return self.log_scale.exp()

    def no_match_logit(self):
        return 10.0 * self.no_match


# --------------------------------------------------------------------------------------------
# the search's scores, differentiable (training): bev's numpy search computes the same numbers
def rotate(x, az_deg):
    """x (K, C, T, T) looking north -> turned clockwise to look along ``az_deg (K,)`` about the
    centre cell, bilinear, zero outside: bev's :meth:`~slicecli.estimators.bev.BevMatcher.rotated`
    (cv2 ``warpAffine``) in torch."""
    a = torch.deg2rad(az_deg.to(x.dtype))
    c, s, z = a.cos(), a.sin(), torch.zeros_like(a)
    # output p_o samples the input at R^T p_o (R: clockwise on screen, y down)
    theta = torch.stack([torch.stack([c, s, z], -1), torch.stack([-s, c, z], -1)], 1)
    grid = F.affine_grid(theta, list(x.shape), align_corners=True)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


def normalised_templates(feat, mask, az_deg):
    """Template features (K, C, T, T) looking north, footprint mask (T, T), azimuths (K,) ->
    ``(templates (K, C, T, T), n_mask (K,))``: turned, masked by the turned mask > 0.5, zero-mean
    per channel and unit-norm under it (bev's NCC template)."""
    K, T = feat.shape[0], feat.shape[-1]
    m = (rotate(mask.expand(K, 1, T, T).to(feat.dtype), az_deg)[:, 0] > 0.5).to(feat.dtype)
    t = rotate(feat, az_deg) * m[:, None]
    nm = m.sum(dim=(1, 2))
    t = (t - t.sum(dim=(2, 3), keepdim=True) / nm.clamp_min(1.0)[:, None, None, None]) * m[:, None]
    return t / (t.pow(2).sum(dim=(1, 2, 3), keepdim=True).sqrt() + 1e-12), nm


def score_volume(tile, tmpl, nm, margin: int = 0):
    """NCC scores of templates at every camera cell: tile (C, Sc, Sc), tmpl (K, C, T, T), nm
    (K,) -> (K, Sc + 2 margin, Sc + 2 margin); cell (y, x) = camera at tile cell (y - margin,
    x - margin) (bev's ``_fft_scores`` for margin 0: ``sum(T * I) / sqrt(n_mask)``, zero tile
    outside). By FFT: the padded tile is ``Sc + 2 R + 2 margin`` cells, no wrap-around."""
    T = tmpl.shape[-1]
    R = (T - 1) // 2
    Sc = tile.shape[-1]
    P = F.pad(tile, (R + margin,) * 4)
    N = P.shape[-1]
    Ft = torch.fft.rfft2(P, s=(N, N))
    Fk = torch.fft.rfft2(tmpl, s=(N, N))
    corr = torch.fft.irfft2((Ft[None] * Fk.conj()).sum(dim=1), s=(N, N))
    n = Sc + 2 * margin
    return corr[:, :n, :n] / nm.clamp_min(1.0).sqrt()[:, None, None]


def no_match_probability(lse, no_match_logit):
    """``p(no match)`` from the log-sum-exp ``lse`` of the scaled scores and the no-match logit
    (any broadcastable tensors or floats): ``sigmoid(b - lse)``."""
    return torch.sigmoid(torch.as_tensor(no_match_logit, dtype=torch.float64) - torch.as_tensor(lse, dtype=torch.float64))


def load_bevnet(path, map_location="cpu"):
    """(BevNet in eval mode, the checkpoint dict) from a ``train slice --config bev-net`` checkpoint (strict)."""
    from slicecli.learned.checkpoint import extract_state_dict, load_state_dict_strict, read_checkpoint

    obj = read_checkpoint(path, map_location)
    c = obj.get("config") or {}
    m = c.get("model") if isinstance(c, dict) else None
    if not isinstance(m, dict) or m.get("name") != "bev-net":
        raise SlicecliError("not a bev-net checkpoint (train it with `slicecli train slice --config bev-net`)", path=path)
    try:
        conf = BevNetConf.from_dict(m)
    except (SlicecliError, TypeError) as exc:
        raise SlicecliError(f"bad config in checkpoint: {exc}", path=path) from None
    model = load_state_dict_strict(BevNet(conf), extract_state_dict(obj, path), path, WHAT)
    model.eval()
    return model, obj
