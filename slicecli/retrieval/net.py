"""The learned retrieval network of ``slicecli train retrieval`` (the Sample4Geo recipe), its
settings and named configs, building and loading it. The trainer is :mod:`slicecli.retrieval.train`,
the ``learned`` encoder that serves it :mod:`slicecli.retrieval.encoders.learned`.

**Network** (:class:`RetrievalNet`). ONE backbone shared by both views, as Sample4Geo: the
panorama (resized to ``pano_size`` = (H, W) px) and the aerial tile (resized to ``tile_size``
px square) go through the same conv net, a global average pool and a linear projection to
``dim``; rows are L2-normalised, so the inner product of a query and a tile is their cosine
similarity. The ``tiny`` backbone is pure torch (residual conv stages, GroupNorm: batch
statistics would differ between the two views and between training batches and single-image
inference). The ``polar-tiny`` config changes the layout (SAFA): see :class:`RetrievalNetConf`.

Configs (:data:`CONFIGS`): ``tiny`` (CPU, this module's network), ``polar-tiny`` and ``paper``
(the fields Sample4Geo uses on VIGOR: timm ``convnext_base`` at 384 x 384 tiles / 384 x 768
panoramas, 1024-d, batch 128, AdamW lr 1e-4, 40 epochs). ``paper`` is documented, **not
runnable here**: it needs timm (which does not import in this environment) and a GPU;
:func:`make_model` refuses it with a one-line error instead of training something else under
its name. Public Sample4Geo weights are served by the ``sample4geo`` encoder.

Checkpoints: :mod:`slicecli.learned.checkpoint` format, ``config["kind"] = "retrieval"``,
``config["model"]`` = :meth:`RetrievalNetConf.to_dict`.

Importing this module needs torch (the optional extra ``learned``); without it the import
raises a one-line SlicecliError.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from slicecli.config import check_keys
from slicecli.errors import SlicecliError
from slicecli.learned.runtime import imagenet_tensor

try:
    import torch
    from torch import nn
except ImportError as exc:  # torch is optional: one line saying what to install, not a traceback
    raise SlicecliError(f"the learned retrieval encoder needs torch ({exc}): pip install 'slicecli[learned]'") from None

#: ``config["kind"]`` of a retrieval checkpoint.
KIND = "retrieval"


@dataclass
class RetrievalNetConf:
    """Network and training settings of the learned retrieval encoder, one record as stored in
    its checkpoints (units: px, deg, m; not the stage's ``RetrieveConf``).

    Network: ``backbone`` tiny | convnext_base (paper, not runnable here); ``pano_size`` (H, W)
    px of the resized panorama; ``tile_size`` px of the resized tile; ``widths`` / ``depths``
    channels and residual blocks per stage (each stage halves the resolution); ``groups``
    GroupNorm groups; ``dim`` embedding size.

    Training: ``epochs``; ``batch_size`` pairs per step; AdamW ``lr`` / ``weight_decay`` with
    ``warmup_epochs`` linear warm-up then cosine decay to ``lr_min_frac * lr`` (per step);
    ``label_smoothing``; ``logit_scale_init`` (log of the inverse temperature); ``gps_sampling``
    batches of geographic neighbours, ``gps_neighbours`` nearest queries considered per seed;
    ``flip`` / ``rot90`` / ``jitter`` augmentations (jitter: +- relative brightness and
    contrast); ``val_every`` epochs between validations (the last epoch always validates);
    ``limit`` / ``val_limit`` first N queries per city (quick runs); ``fit_limit`` the training-set
    R@k (over-fitting check) on N evenly spaced training queries only (None = all); ``seed``.

    Cross-view layout (the ``polar-tiny`` config; all off in ``tiny``): ``tile_polar`` resamples
    the (resized) tile inside the network onto a ``pano_size`` polar grid aligned with the
    north-aligned panorama column for column (:func:`polar_grid`, SAFA's transform);
    ``polar_r_max`` the outermost radius as a fraction of the half tile; ``polar_rows`` ``linear``
    (SAFA: radius linear in the row) or ``ground`` (row at elevation e samples the ground at
    ``camera_height_m / tan|e|``, the panorama's own geometry below the horizon, mirrored above
    it; ``tile_span_m`` the tile's side on the ground); ``shared`` one backbone
    for both views (Sample4Geo) or one per view (SAFA); ``pool`` ``avg`` (global average: the
    embedding forgets where things are) or ``flatten`` (the final feature map, azimuth by
    azimuth, goes into the linear head: the layout is kept, as SAFA's spatial-aware pooling).

    Fine-tuning and hard negatives (:mod:`slicecli.retrieval.batches`): ``init`` a retrieval
    checkpoint (path or shipped model name) whose weights (logit scale included) start the
    training, loaded strictly: its network must be this one; ``exclude_semi`` keeps a query's
    semi-positives out of its batch's negatives; ``dss_start`` the first epoch whose batches
    are built by dynamic similarity sampling from the model of that epoch's start (None: GPS
    batches throughout), ``dss_range`` / ``dss_select`` Sample4Geo's ``neighbour_range`` /
    ``neighbour_select`` (mined tiles considered / taken per seed), ``dss_extra`` mined tiles
    per batch that join as negatives without a query of their own (0: Sample4Geo's pairs only).
    """

    name: str = "tiny"
    backbone: str = "tiny"
    pano_size: tuple = (64, 128)
    tile_size: int = 96
    widths: tuple = (24, 48, 96, 160)
    depths: tuple = (1, 1, 2, 1)
    groups: int = 8
    dim: int = 128
    epochs: int = 40
    batch_size: int = 32
    lr: float = 5e-4  # 2e-3 collapsed every embedding to one point on SynthC (loss stuck at ln B)
    weight_decay: float = 0.05
    warmup_epochs: int = 2
    lr_min_frac: float = 0.02
    label_smoothing: float = 0.1
    logit_scale_init: float = math.log(1 / 0.07)
    gps_sampling: bool = False  # Sample4Geo's GPS batches: no measurable gain on SynthC (model card), so opt-in
    gps_neighbours: int = 16
    flip: bool = True
    rot90: bool = True
    jitter: float = 0.2
    val_every: int = 5  # a validation encodes every tile of the city: 4x an epoch of tiny training on SynthC
    limit: int | None = None
    val_limit: int | None = None
    fit_limit: int | None = None
    seed: int = 0
    tile_polar: bool = False
    polar_r_max: float = 1.0
    polar_rows: str = "linear"
    tile_span_m: float = 70.4
    camera_height_m: float = 2.5
    shared: bool = True
    pool: str = "avg"
    init: str | None = None
    exclude_semi: bool = False
    dss_start: int | None = None
    dss_range: int = 128
    dss_select: int = 64
    dss_extra: int = 0

    def __post_init__(self):
        self.pano_size = tuple(int(v) for v in self.pano_size)
        self.widths = tuple(int(v) for v in self.widths)
        self.depths = tuple(int(v) for v in self.depths)
        if self.backbone not in ("tiny", "convnext_base"):
            raise SlicecliError(f"retrieval: backbone must be tiny or convnext_base, got {self.backbone!r}")
        if len(self.pano_size) != 2 or min(self.pano_size) < 16 or self.tile_size < 16:
            raise SlicecliError("retrieval: pano_size = [H, W] and tile_size must be >= 16 px")
        if len(self.widths) != len(self.depths) or not self.widths or min(self.widths) < 1:
            raise SlicecliError("retrieval: widths and depths must be lists of the same length")
        if any(w % self.groups for w in self.widths):
            raise SlicecliError(f"retrieval: every width must be divisible by groups={self.groups}")
        if self.epochs < 1 or self.batch_size < 2 or self.dim < 1 or self.val_every < 1:
            raise SlicecliError("retrieval: epochs >= 1, batch_size >= 2, dim >= 1, val_every >= 1 required")
        if not 0 <= self.label_smoothing < 1:
            raise SlicecliError(f"retrieval: label_smoothing must be in [0, 1), got {self.label_smoothing}")
        if self.pool not in ("avg", "flatten"):
            raise SlicecliError(f"retrieval: pool must be avg or flatten, got {self.pool!r}")
        if self.polar_rows not in ("linear", "ground"):
            raise SlicecliError(f"retrieval: polar_rows must be linear or ground, got {self.polar_rows!r}")
        if self.tile_span_m <= 0 or self.camera_height_m <= 0:
            raise SlicecliError("retrieval: tile_span_m and camera_height_m must be > 0")
        if not 0 < self.polar_r_max <= 1.5:
            raise SlicecliError(f"retrieval: polar_r_max must be in (0, 1.5], got {self.polar_r_max}")
        if self.dss_start is not None and (self.dss_start < 0 or self.dss_range < 1 or self.dss_select < 1
                                           or self.dss_extra < 0):
            raise SlicecliError("retrieval: dss_start >= 0, dss_range >= 1, dss_select >= 1, dss_extra >= 0 required")
        if self.pool == "flatten" and not self.tile_polar and self.pano_size != (self.tile_size,) * 2:
            raise SlicecliError("retrieval: pool=flatten needs both views the same size (tile_polar=true, or a "
                                "square pano_size equal to tile_size)")

    @classmethod
    def from_dict(cls, d: dict):
        return cls(**check_keys(cls, d, "retrieval"))

    def to_dict(self) -> dict:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


CONFIGS = {
    "tiny": {},
    # SAFA-style layout on the tiny backbone: the tile polar-resampled onto the panorama's grid,
    # one backbone per view, the azimuth layout kept in the head (model card retrieval_polar_tiny.md)
    "polar-tiny": {"pano_size": (64, 256), "tile_size": 128, "tile_polar": True, "shared": False, "pool": "flatten",
                   "widths": (16, 32, 64), "depths": (1, 1, 1), "dim": 256, "epochs": 12, "batch_size": 64,
                   "lr": 1e-3, "warmup_epochs": 1, "gps_sampling": True, "gps_neighbours": 64, "val_every": 2,
                   "fit_limit": 400},
    # Sample4Geo on VIGOR (SPEC 5.5, the paper's retrieval stage); documented, not runnable here.
    "paper": {"backbone": "convnext_base", "pano_size": (384, 768), "tile_size": 384, "dim": 1024,
              "epochs": 40, "batch_size": 128, "lr": 1e-4, "weight_decay": 0.01, "warmup_epochs": 1,
              "gps_sampling": True, "gps_neighbours": 64, "rot90": True, "jitter": 0.0},
}
# polar-tiny carried further for unseen, harder cities (model card retrieval_polar_tiny_v2.md):
# no semi-positive among a batch's negatives, dynamic similarity sampling from epoch 1 on
# (Sample4Geo's neighbour_select = batch / 2 of neighbour_range = batch) and as many extra
# mined tiles per batch; meant to fine-tune (init = retrieval_polar_tiny) at half the lr
CONFIGS["polar-tiny-dss"] = {**CONFIGS["polar-tiny"], "lr": 5e-4, "exclude_semi": True, "dss_start": 1,
                             "dss_range": 64, "dss_select": 32, "dss_extra": 32}


def make_conf(name: str = "tiny", sets: dict | None = None) -> RetrievalNetConf:
    """Named config ``name`` with ``sets`` overrides; unknown names or keys are errors."""
    if name not in CONFIGS:
        raise SlicecliError(f"unknown retrieval config {name!r}; choose one of {', '.join(CONFIGS)}")
    d = {**CONFIGS[name], **dict(sets or {})}
    d.setdefault("name", name)
    return RetrievalNetConf.from_dict(d)


# --------------------------------------------------------------------------------------------
# network


class Block(nn.Module):
    """Residual 3x3-3x3 conv block, GroupNorm, GELU (``stride`` 2 halves the resolution)."""

    def __init__(self, cin, cout, stride, groups):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.norm1 = nn.GroupNorm(groups, cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.norm2 = nn.GroupNorm(groups, cout)
        self.skip = None
        if stride != 1 or cin != cout:
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.GroupNorm(groups, cout))
        self.act = nn.GELU()

    def forward(self, x):
        y = self.act(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return self.act(y + (x if self.skip is None else self.skip(x)))


class Backbone(nn.Module):
    """Stride-4 stem, residual stages (each after the first halves the resolution)."""

    def __init__(self, conf):
        super().__init__()
        g = conf.groups
        w0 = conf.widths[0]
        # stride-4 stem: the images are small, the first stage works at 1/4 resolution
        self.stem = nn.Sequential(nn.Conv2d(3, w0, 3, 2, 1, bias=False), nn.GroupNorm(g, w0), nn.GELU(),
                                  nn.Conv2d(w0, w0, 3, 2, 1, bias=False), nn.GroupNorm(g, w0), nn.GELU())
        stages, cin = [], w0
        for i, (w, d) in enumerate(zip(conf.widths, conf.depths)):
            blocks = [Block(cin, w, 1 if i == 0 else 2, g)]
            blocks += [Block(w, w, 1, g) for _ in range(d - 1)]
            stages.append(nn.Sequential(*blocks))
            cin = w
        self.stages = nn.Sequential(*stages)

    def forward(self, x):
        return self.stages(self.stem(x))


class RetrievalNet(nn.Module):
    """Backbone(s) for panoramas (B, 3, H, W) and tiles (B, 3, T, T): ImageNet-normalised
    RGB float32 -> (B, dim) L2-normalised embeddings; ``forward(x, view)`` with ``view``
    ``"pano"`` or ``"tile"`` (the ``tiny`` config treats both alike). ``logit_scale``: the
    InfoNCE inverse temperature (log), a parameter as in CLIP / Sample4Geo.

    With ``tile_polar`` a tile is first resampled (bilinear, :func:`polar_grid`) onto the
    panorama's (H, W) azimuth grid; with ``shared=False`` tiles go through a second backbone
    (``tile_backbone``); with ``pool="flatten"`` the final (C, h, w) feature map is flattened
    into the head instead of averaged."""

    def __init__(self, conf: RetrievalNetConf):
        super().__init__()
        self.conf = conf
        self._legacy = conf.shared and not conf.tile_polar and conf.pool == "avg"
        if self._legacy:  # the original tiny layout, parameter for parameter (shipped checkpoints)
            bb = Backbone(conf)
            self.stem, self.stages = bb.stem, bb.stages
        else:
            self.backbone = Backbone(conf)
            if not conf.shared:
                self.tile_backbone = Backbone(conf)
        if conf.tile_polar:
            self.register_buffer("polar_grid", torch.from_numpy(polar_grid(conf)[None]), persistent=False)
        cin = conf.widths[-1]
        if conf.pool == "flatten":
            with torch.no_grad():
                h, w = self._features(torch.zeros(1, 3, *conf.pano_size), "pano").shape[2:]
            cin *= int(h) * int(w)
        self.head = nn.Linear(cin, conf.dim)
        self.logit_scale = nn.Parameter(torch.tensor(float(conf.logit_scale_init)))

    def _features(self, x, view):
        if self._legacy:
            return self.stages(self.stem(x))
        if view == "tile" and not self.conf.shared:
            return self.tile_backbone(x)
        return self.backbone(x)

    def polar(self, x):
        """(B, 3, T, T) tiles -> (B, 3, H, W) polar images (:func:`polar_grid`)."""
        g = self.polar_grid.expand(x.shape[0], -1, -1, -1)  # x.shape, not len(x): the ONNX trace keeps the batch symbolic
        return torch.nn.functional.grid_sample(x, g, mode="bilinear", padding_mode="border", align_corners=False)

    def _final_map(self, x, view):
        """(B, 3, H, W) images of ``view`` -> the final (B, C, h, w) feature map (tiles polar-resampled first)."""
        if view not in ("pano", "tile"):
            raise ValueError(f"view must be pano or tile, got {view!r}")
        if view == "tile" and self.conf.tile_polar:
            x = self.polar(x)
        return self._features(x, view)

    def _embed(self, f):
        """(B, C, h, w) final maps -> (B, dim) unit embeddings (the head)."""
        f = f.flatten(1) if self.conf.pool == "flatten" else f.mean(dim=(2, 3))
        return torch.nn.functional.normalize(self.head(f), dim=-1)

    def forward(self, x, view: str = "pano"):
        return self._embed(self._final_map(x, view))

    def rolled(self, x, view: str, rolls: int):
        """(B, 3, H, W) images -> (rolls, B, dim) unit embeddings: the head applied to the final
        (C, h, w) map rolled right by j * w / rolls columns, j = 0 .. rolls - 1 (j = 0: ``forward``).
        On a ``tile_polar`` + ``flatten`` net, whose columns are azimuth sectors of both views, a roll
        by a quarter of the width is the trainer's quarter-turn pair seen after the backbone: one
        backbone pass, ``rolls`` heads. It differs from encoding the turned image near the roll's
        seams (the convolutions pad with zeros, not around the circle)."""
        if not (self.conf.tile_polar and self.conf.pool == "flatten"):
            raise ValueError("feature rolls need a tile_polar net with pool = flatten (polar-tiny)")
        f = self._final_map(x, view)
        w = int(f.shape[3])
        if rolls < 1 or w % rolls:
            raise ValueError(f"feature rolls must divide the final map's width {w}, got {rolls}")
        return torch.stack([self._embed(torch.roll(f, j * (w // rolls), dims=3)) for j in range(rolls)])


class RetrievalView(nn.Module):
    """One view's embedding, ``forward(x) = net(x, view)`` (or its ``rolls`` feature rolls): what
    the ONNX export of the learned encoder's ``mode=onnx`` traces (the batch symbolic)."""

    inputs, outputs = ("images",), ("embeddings",)
    dynamic_axes = {"images": {0: "batch"}, "embeddings": {0: "batch"}}

    def __init__(self, net: RetrievalNet, view: str, rolls: int = 1):
        super().__init__()
        self.net, self.view, self.rolls = net, view, int(rolls)

    def forward(self, x):
        """(B, dim) embeddings, or (B, rolls, dim) with ``rolls`` > 1 (:meth:`RetrievalNet.rolled`)."""
        if self.rolls > 1:
            return self.net.rolled(x, self.view, self.rolls).transpose(0, 1)
        return self.net(x, self.view)

    def example(self):
        """One seeded image of the view's size (the graph's sizes but the batch are fixed)."""
        c = self.net.conf
        size = c.pano_size if self.view == "pano" else (c.tile_size, c.tile_size)
        return (torch.randn(1, 3, *size, generator=torch.Generator().manual_seed(0)),)


def make_model(conf: RetrievalNetConf):
    """A :class:`RetrievalNet` for ``conf`` (seed torch first for a reproducible init)."""
    if conf.backbone != "tiny":
        raise SlicecliError(f"retrieval backbone {conf.backbone!r} (config {conf.name!r}) needs timm and a GPU and is "
                            "not runnable in this build; use --config tiny, or the 'sample4geo' encoder for public "
                            "Sample4Geo weights")
    return RetrievalNet(conf)


def polar_pixels(conf: RetrievalNetConf) -> tuple:
    """(x, y) px of the tile sample behind each cell of the (H, W) = ``pano_size`` polar grid,
    in the resized ``tile_size`` px tile (continuous coordinates, pixel k spans [k, k+1), x east,
    y south, the tile centre at T/2).

    Column j looks at azimuth ``a_j = 360 (j + 0.5 - W/2) / W`` deg clockwise from north (the
    panorama's convention: its centre column looks north); row i (0 = top) lies at ground radius
    ``r_i = R (1 - (i + 0.5) / H)`` px with ``R = polar_r_max * T / 2``: the top row is the
    outermost ring (towards the panorama's horizon), the bottom row the tile centre (the ground
    under the camera), as SAFA's polar transform. ``x = T/2 + r sin a``, ``y = T/2 - r cos a``.
    With ``polar_rows="ground"`` row i (elevation ``e_i = 90 - 180 (i + 0.5) / H`` deg, as the
    panorama's rows) lies at ``r_i = min(R, h / tan|e_i| * T / tile_span_m)`` px (h = camera
    height): where the panorama sees the ground at that radius (rows above the horizon mirror
    those below it: a facade's foot stands where its roof begins)."""
    H, W = conf.pano_size
    T = float(conf.tile_size)
    R = conf.polar_r_max * T / 2.0
    if conf.polar_rows == "ground":
        e = np.radians(np.abs(90.0 - 180.0 * (np.arange(H) + 0.5) / H))
        r = np.minimum(R, conf.camera_height_m / np.maximum(np.tan(e), 1e-9) * T / conf.tile_span_m)
    else:
        r = R * (1.0 - (np.arange(H) + 0.5) / H)
    a = np.radians(360.0 * (np.arange(W) + 0.5 - W / 2.0) / W)
    x = T / 2.0 + r[:, None] * np.sin(a)[None, :]
    y = T / 2.0 - r[:, None] * np.cos(a)[None, :]
    return x, y


def polar_grid(conf: RetrievalNetConf) -> np.ndarray:
    """(H, W, 2) float32 ``grid_sample`` grid (align_corners=False: -1 and 1 are the tile's outer
    edges) of :func:`polar_pixels`."""
    x, y = polar_pixels(conf)
    T = float(conf.tile_size)
    return np.stack([2.0 * x / T - 1.0, 2.0 * y / T - 1.0], axis=-1).astype(np.float32)


def embed(model, imgs: np.ndarray, batch_size: int = 64, advance=None, view: str = "pano") -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, dim) float32 L2-normalised rows of ``view`` (pano | tile), in
    eval mode, batched."""
    model.eval()
    out = np.empty((len(imgs), model.conf.dim), np.float32)
    with torch.no_grad():
        for a in range(0, len(imgs), batch_size):
            y = model(imagenet_tensor(imgs[a:a + batch_size]), view)
            out[a:a + len(y)] = y.numpy()
            if advance:
                advance(len(y))
    return out


def load_retrieval_model(path, map_location="cpu"):
    """(RetrievalNet in eval mode, checkpoint dict). Strict: a file that is not a retrieval
    checkpoint of this network (a slice-net checkpoint, a random dict, another size) raises a
    one-line SlicecliError naming the file and the missing / unexpected / mismatched keys. A
    plain state_dict (also DDP ``module.``-prefixed) is read with the ``tiny`` config."""
    from slicecli.learned.checkpoint import extract_state_dict, load_state_dict_strict, read_checkpoint

    obj = read_checkpoint(path, map_location)
    cfg = obj.get("config")
    if isinstance(cfg, dict) and cfg.get("kind") == KIND and isinstance(cfg.get("model"), dict):
        try:
            conf = RetrievalNetConf.from_dict(cfg["model"])
        except SlicecliError as exc:
            raise SlicecliError(f"bad config in retrieval checkpoint: {exc}", path=path) from None
    else:  # not ours, or a plain state_dict: the key check below says what does not fit
        conf = make_conf("tiny")
    sd = extract_state_dict(obj, path)
    model = make_model(conf)
    load_state_dict_strict(model, sd, path, f"retrieval encoder ({conf.name})")
    model.eval()
    return model, obj
