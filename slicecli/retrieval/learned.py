"""A learned retrieval encoder and its trainer (``slicecli train retrieval``): the Sample4Geo recipe.

**Network** (:class:`RetrievalNet`). ONE backbone shared by both views, as Sample4Geo: the
panorama (resized to ``pano_size`` = (H, W) px) and the aerial tile (resized to ``tile_size``
px square) go through the same conv net, a global average pool and a linear projection to
``dim``; rows are L2-normalised, so the inner product of a query and a tile is their cosine
similarity. The ``tiny`` backbone is pure torch (residual conv stages, GroupNorm: batch
statistics would differ between the two views and between training batches and single-image
inference).

**Loss** (:func:`symmetric_infonce`). For a batch of B (panorama, positive tile) pairs the
logits are ``exp(logit_scale) * Q @ T.T`` (B x B); the loss is the mean of the query->tile and
tile->query cross-entropies against the diagonal, with label smoothing 0.1. ``logit_scale`` is
learnable, initialised to ``log(1 / 0.07)`` (CLIP, Sample4Geo) and clamped at ``log(100)``.

**Batches.** With ``gps_sampling`` (Sample4Geo's "GPS-sampling") a batch is built from a seeded
random seed query plus its geographically nearest training queries, so each batch holds
neighbouring places whose tiles overlap: hard negatives. A batch never holds two queries
with the same positive tile (that would be a false negative on the diagonal's row).

**Augmentation** (training only, seeded per epoch and sample), both views changed together so
the pair stays a true match: a horizontal flip of the tile with the panorama mirrored (azimuth
``a -> -a`` in both), and, with ``rot90``, a rotation of the tile by ``k * 90`` deg clockwise
with the panorama rolled by ``k * W / 4`` columns (azimuth ``a -> a + 90 k`` in both; exact on a
square pixel grid, the camera stays in the tile). Optional brightness / contrast jitter per view.

**Data handling.** Every image is decoded and resized ONCE at start-up to uint8 arrays
(:func:`load_images`; the same resize the encoder uses at inference), so an epoch never decodes
a PNG. Validation: every ``val_every`` epochs (and the last) R@1/5/10/1% of the held-out split's
queries against ALL tiles of the city's ``satellite_list.txt`` (also tiles positive for no
query), computed by :mod:`slicecli.retrieval.metrics` as ``slicecli retrieve`` does; the same
numbers on the training queries show over-fitting.

Deterministic on the CPU: seeded init, ``torch.use_deterministic_algorithms(True)``, per-epoch
RNGs ``(seed, epoch)`` (so ``--resume`` gives the uninterrupted run's result), plain loops.
A checkpoint (:mod:`slicecli.learned.checkpoint` format, ``config["kind"] = "retrieval"``) is
written atomically after every epoch with config and metrics.

Configs: ``tiny`` (CPU, this module's network) and ``paper`` (the fields Sample4Geo uses on
VIGOR: timm ``convnext_base`` at 384 x 384 tiles / 384 x 768 panoramas, 1024-d, batch 128,
AdamW lr 1e-4, 40 epochs). ``paper`` is documented, **not runnable here**: it needs timm (which
does not import in this environment) and a GPU; :func:`make_model` refuses it with a one-line
error instead of training something else under its name. Public Sample4Geo weights are served
by the ``sample4geo`` encoder.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.learned.runtime import imagenet_tensor

KIND = "retrieval"


# --------------------------------------------------------------------------------------------
# config

@dataclass
class RetrievalConf:
    """Network and training settings (units: px, deg, m).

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
        if self.pool == "flatten" and not self.tile_polar and self.pano_size != (self.tile_size,) * 2:
            raise SlicecliError("retrieval: pool=flatten needs both views the same size (tile_polar=true, or a "
                                "square pano_size equal to tile_size)")

    @classmethod
    def from_dict(cls, d: dict):
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SlicecliError(f"unknown retrieval setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**d)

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


def make_conf(name: str = "tiny", sets: dict | None = None) -> RetrievalConf:
    """Named config ``name`` with ``sets`` overrides; unknown names or keys are errors."""
    if name not in CONFIGS:
        raise SlicecliError(f"unknown retrieval config {name!r}; choose one of {', '.join(CONFIGS)}")
    d = {**CONFIGS[name], **dict(sets or {})}
    d.setdefault("name", name)
    return RetrievalConf.from_dict(d)


# --------------------------------------------------------------------------------------------
# network

def _torch():
    try:
        import torch
    except ImportError as exc:
        raise SlicecliError(f"the learned retrieval encoder needs torch ({exc}): pip install 'slicecli[learned]'") from None
    return torch


def make_model(conf: RetrievalConf):
    """A :class:`RetrievalNet` for ``conf`` (seed torch first for a reproducible init)."""
    if conf.backbone != "tiny":
        raise SlicecliError(f"retrieval backbone {conf.backbone!r} (config {conf.name!r}) needs timm and a GPU and is "
                            "not runnable in this build; use --config tiny, or the 'sample4geo' encoder for public "
                            "Sample4Geo weights")
    _torch()
    return RetrievalNet(conf)


def _build_classes():
    torch = _torch()
    nn = torch.nn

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

        def __init__(self, conf: RetrievalConf):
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
            g = self.polar_grid.expand(len(x), -1, -1, -1)
            return torch.nn.functional.grid_sample(x, g, mode="bilinear", padding_mode="border", align_corners=False)

        def forward(self, x, view: str = "pano"):
            if view not in ("pano", "tile"):
                raise ValueError(f"view must be pano or tile, got {view!r}")
            if view == "tile" and self.conf.tile_polar:
                x = self.polar(x)
            f = self._features(x, view)
            f = f.flatten(1) if self.conf.pool == "flatten" else f.mean(dim=(2, 3))
            return torch.nn.functional.normalize(self.head(f), dim=-1)

    return RetrievalNet


_CLASSES = {}


def RetrievalNet(conf: RetrievalConf):  # noqa: N802 - a factory that looks like the class
    """Build the network (the torch classes are defined on first use: torch stays optional)."""
    if "net" not in _CLASSES:
        _CLASSES["net"] = _build_classes()
    return _CLASSES["net"](conf)


def polar_pixels(conf: RetrievalConf) -> tuple:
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


def polar_grid(conf: RetrievalConf) -> np.ndarray:
    """(H, W, 2) float32 ``grid_sample`` grid (align_corners=False: -1 and 1 are the tile's outer
    edges) of :func:`polar_pixels`."""
    x, y = polar_pixels(conf)
    T = float(conf.tile_size)
    return np.stack([2.0 * x / T - 1.0, 2.0 * y / T - 1.0], axis=-1).astype(np.float32)


def n_parameters(model) -> int:
    return int(sum(p.numel() for p in model.parameters()))


# --------------------------------------------------------------------------------------------
# images

def resize_rgb(img: np.ndarray, size) -> np.ndarray:
    """(H0, W0, 3) uint8 -> (H, W, 3) uint8 with ``size`` = (H, W): area when shrinking (no
    aliasing), bilinear when growing. Training and inference both use this."""
    import cv2

    h, w = int(size[0]), int(size[1])
    interp = cv2.INTER_AREA if img.shape[0] > h or img.shape[1] > w else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


def load_images(paths, size, *, desc="images", progress=True) -> np.ndarray:
    """Decode and resize every image once: (N, H, W, 3) uint8 RGB (size = (H, W))."""
    from slicecli.retrieval.encoders import progress_bar, read_rgb

    paths = list(paths)
    out = np.empty((len(paths), int(size[0]), int(size[1]), 3), np.uint8)
    with progress_bar(desc, len(paths), progress) as adv:
        for i, p in enumerate(paths):
            out[i] = resize_rgb(read_rgb(p), size)
            adv(1)
    return out


def augment_pair(pano: np.ndarray, tile: np.ndarray, conf: RetrievalConf, rng) -> tuple:
    """A consistently augmented (panorama (H, W, 3), tile (T, T, 3)) uint8 pair.

    Flip: tile mirrored left-right (x -> T-1-x: azimuth a -> -a about north) and the panorama
    mirrored (column u -> W-1-u; its centre column looks north, so also a -> -a). Rotation by
    k * 90 deg clockwise: tile ``rot90(k=-k)`` (north goes to east: a -> a + 90 k) and the
    panorama rolled right by k * W/4 columns (the content at azimuth a moves to a + 90 k).
    """
    if conf.flip and rng.random() < 0.5:
        pano, tile = pano[:, ::-1], tile[:, ::-1]
    if conf.rot90:
        k = int(rng.integers(0, 4))
        if k:
            W = pano.shape[1]
            if W % 4:
                raise SlicecliError(f"retrieval: rot90 needs a panorama width divisible by 4, got {W}")
            tile = np.rot90(tile, k=-k)
            pano = np.roll(pano, k * W // 4, axis=1)
    if conf.jitter > 0:
        out = []
        for img in (pano, tile):  # each view on its own: the two cameras differ in exposure
            b = 1.0 + rng.uniform(-conf.jitter, conf.jitter)
            c = 1.0 + rng.uniform(-conf.jitter, conf.jitter)
            f = img.astype(np.float32)
            m = f.mean()
            out.append(np.clip((f - m) * c + m * b, 0, 255).astype(np.uint8))
        pano, tile = out
    return np.ascontiguousarray(pano), np.ascontiguousarray(tile)


# --------------------------------------------------------------------------------------------
# loss, batches, schedule

def symmetric_infonce(q, t, logit_scale, label_smoothing: float = 0.1):
    """Sample4Geo / CLIP loss. q, t: (B, D) L2-normalised; logit_scale: scalar tensor (log of the
    inverse temperature, clamped at log 100). Returns the mean of the two cross-entropies of
    ``exp(logit_scale) q t^T`` (rows: query->tile; columns: tile->query) against the diagonal."""
    torch = _torch()
    F = torch.nn.functional
    scale = logit_scale.clamp(max=math.log(100.0)).exp()
    logits = scale * (q @ t.T)
    target = torch.arange(len(q), device=q.device)
    return 0.5 * (F.cross_entropy(logits, target, label_smoothing=label_smoothing)
                  + F.cross_entropy(logits.T, target, label_smoothing=label_smoothing))


NEAR_BLOCK = 512  # query rows per block of the neighbour search: (512, n) float64 distances


def gps_neighbours(xy: np.ndarray, k: int, block: int = NEAR_BLOCK) -> np.ndarray:
    """(n, min(k, n - 1)) int64: row i lists the queries nearest to query i (``xy`` (n, 2), m),
    nearest first, ties in index order, the first of the sorted row (query i itself) left out:
    exactly ``np.argsort(D, axis=1, kind="stable")[:, 1:k + 1]`` of the full (n, n) distance
    matrix D, but in row blocks (memory O(block n), not O(n^2): the dense version peaked at 17.8 GiB
    for 24,000 queries) and selecting the k + 1 smallest per row instead of sorting whole rows."""
    xy = np.asarray(xy, np.float64)
    if not np.isfinite(xy).all():
        raise SlicecliError("a query position is not finite (GPS sampling needs every query's lat/lon)")
    n = len(xy)
    m = max(min(int(k), n - 1), 0) + 1  # the k nearest plus the row's first entry (itself)
    out = np.empty((n, m - 1), np.int64)
    for a in range(0, n, block):
        b = min(n, a + block)
        d = np.hypot(xy[a:b, None, 0] - xy[None, :, 0], xy[a:b, None, 1] - xy[None, :, 1])
        # the m-th smallest distance per row; every entry up to it (ties included) is a candidate
        thr = np.partition(d, m - 1, axis=1)[:, m - 1] if m < n else d.max(axis=1)
        rows, cols = np.nonzero(d <= thr[:, None])
        order = np.lexsort((cols, d[rows, cols], rows))  # by row, then distance, then index (= stable)
        rows, cols = rows[order], cols[order]
        start = np.searchsorted(rows, np.arange(b - a))
        out[a:b] = cols[start[:, None] + np.arange(1, m)]
    return out


def make_batches(n: int, batch_size: int, rng, *, positives=None, xy=None, neighbours: int = 0,
                 near: np.ndarray | None = None) -> list:
    """Index batches of one epoch, each of >= 2 queries (a single leftover query is dropped:
    InfoNCE needs a negative).

    positives: (n,) positive-tile ids; two queries with the same positive never share a batch.
    xy: (n, 2) local metric positions (m); with ``neighbours`` > 0 (GPS sampling) a batch is
    filled from a random unused seed query's ``neighbours`` nearest unused queries before the
    next seed is drawn. ``near``: those neighbours already computed (:func:`gps_neighbours`; they
    do not change between epochs).
    """
    order = [int(i) for i in rng.permutation(n)]
    pos = np.arange(n) if positives is None else np.asarray(positives)
    if near is None and xy is not None and neighbours > 0:
        near = gps_neighbours(xy, neighbours)
    used = np.zeros(n, bool)
    batches, cur, cur_pos = [], [], set()

    def add(i):
        if used[i] or pos[i] in cur_pos:
            return False
        used[i] = True
        cur.append(i)
        cur_pos.add(pos[i])
        return True

    for s in order:
        if used[s]:
            continue
        if not add(s):
            continue  # same positive as one already in the batch: a later batch takes it
        if near is not None:
            for j in near[s]:
                if len(cur) >= batch_size:
                    break
                add(int(j))
        if len(cur) >= batch_size:
            batches.append(cur)
            cur, cur_pos = [], set()
    # queries left out by the duplicate-positive rule: their own batches
    rest = [i for i in order if not used[i]]
    for i in rest:
        if len(cur) >= batch_size or pos[i] in cur_pos:
            if len(cur) >= 2:
                batches.append(cur)
            cur, cur_pos = [], set()
        add(i)
    if len(cur) >= 2:
        batches.append(cur)
    return batches


def lr_at(conf: RetrievalConf, step: int, steps_per_epoch: int) -> float:
    """Linear warm-up over ``warmup_epochs``, then cosine from ``lr`` to ``lr_min_frac * lr``."""
    total = max(1, conf.epochs * steps_per_epoch)
    warm = conf.warmup_epochs * steps_per_epoch
    if step < warm:
        return conf.lr * (step + 1) / warm
    f = 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm))))
    return conf.lr * (conf.lr_min_frac + (1.0 - conf.lr_min_frac) * f)


def train_step(model, optimizer, panos, tiles, conf: RetrievalConf) -> float:
    """One AdamW step on uint8 batches panos (B, H, W, 3), tiles (B, T, T, 3); returns the loss."""
    model.train()
    optimizer.zero_grad(set_to_none=True)
    loss = symmetric_infonce(model(imagenet_tensor(panos), "pano"), model(imagenet_tensor(tiles), "tile"), model.logit_scale,
                             conf.label_smoothing)
    loss.backward()
    optimizer.step()
    return float(loss.detach())


def embed(model, imgs: np.ndarray, batch_size: int = 64, advance=None, view: str = "pano") -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, dim) float32 L2-normalised rows of ``view`` (pano | tile), in
    eval mode, batched."""
    torch = _torch()
    model.eval()
    out = np.empty((len(imgs), model.conf.dim), np.float32)
    with torch.no_grad():
        for a in range(0, len(imgs), batch_size):
            y = model(imagenet_tensor(imgs[a:a + batch_size]), view)
            out[a:a + len(y)] = y.numpy()
            if advance:
                advance(len(y))
    return out


# --------------------------------------------------------------------------------------------
# data

@dataclass
class RetrievalData:
    """Pre-resized images of one training or validation set: ``panos`` (N, H, W, 3) and the index
    of each query's positive in ``tiles`` (M, T, T, 3, all tiles of its city; several cities are
    concatenated), ``semi`` (N, 3) semi-positive indices (-1 = none), ``xy`` (N, 2) query
    positions (m, local equirectangular; cities are set 1e7 m apart), ``query_ids``."""

    panos: np.ndarray
    positive: np.ndarray
    semi: np.ndarray
    xy: np.ndarray
    query_ids: list
    tiles: np.ndarray | None = None
    n_tiles: int = 0
    cities: list = field(default_factory=list)


def read_queries(root, cities, split, limit=None):
    """[(city, queries, tile names)] of ``split`` for each city, first ``limit`` queries each."""
    from slicecli.datasets.vigor import read_satellite_list, read_split

    out = []
    for city in cities:
        sp = read_split(root, city, split)
        qs = sp.queries[:limit] if limit else sp.queries
        if not qs:
            raise SlicecliError("no usable query in the split", path=sp.path)
        out.append((city, qs, read_satellite_list(root, city)))
    return out


def build_data(root, cities, split, conf: RetrievalConf, *, limit=None, tile_cache=None, progress=True):
    """:class:`RetrievalData` for ``split``; ``tile_cache`` {city: (names, resized tiles)} shares
    the decoded tiles between the training and validation sets."""
    root = Path(root)
    tile_cache = {} if tile_cache is None else tile_cache
    panos, pos, semi, xy, qids, tiles, offset = [], [], [], [], [], [], 0
    for ci, (city, qs, names) in enumerate(read_queries(root, cities, split, limit)):
        if city not in tile_cache:
            tile_cache[city] = (names, load_images([root / city / "satellite" / n for n in names],
                                                   (conf.tile_size, conf.tile_size), desc=f"{city}: tiles",
                                                   progress=progress))
        names, timgs = tile_cache[city]
        where = {n: i for i, n in enumerate(names)}
        lst = root / "splits" / city / "satellite_list.txt"
        for q in qs:
            if q.positive.name not in where:
                raise SlicecliError(f"positive tile {q.positive.name} of query {q.query_id} is not in {lst}",
                                    line=q.line)
        panos.append(load_images([q.pano_path for q in qs], conf.pano_size, desc=f"{city}: panoramas",
                                 progress=progress))
        pos.append(np.array([where[q.positive.name] + offset for q in qs], np.int64))
        semi.append(np.array([[where[t.name] + offset if t.name in where else -1 for t in q.semi_positives[:3]]
                              + [-1] * (3 - len(q.semi_positives[:3])) for q in qs], np.int64))
        lat = np.array([q.lat for q in qs])
        lon = np.array([q.lon for q in qs])
        lat0 = float(np.mean(lat))
        xy.append(np.stack([(lon - lon.mean()) * 111195.0 * math.cos(math.radians(lat0)),
                            (lat - lat0) * 111195.0 + 1e7 * ci], axis=1))
        qids += [q.query_id for q in qs]
        tiles.append(timgs)
        offset += len(names)
    return RetrievalData(np.concatenate(panos), np.concatenate(pos), np.concatenate(semi), np.concatenate(xy), qids,
                         np.concatenate(tiles) if len(tiles) > 1 else tiles[0], offset, list(cities))


def fit_subset(data: RetrievalData, n) -> RetrievalData:
    """``n`` evenly spaced queries of ``data`` (all its tiles); ``data`` itself if n is None or >= its size."""
    if n is None or n >= len(data.panos):
        return data
    idx = np.unique(np.linspace(0, len(data.panos) - 1, max(1, int(n))).round().astype(np.int64))
    return RetrievalData(data.panos[idx], data.positive[idx], data.semi[idx], data.xy[idx],
                         [data.query_ids[i] for i in idx], data.tiles, data.n_tiles, list(data.cities))


def evaluate(model, data: RetrievalData, t_emb=None) -> tuple:
    """(metrics, tile embeddings): R@1/5/10/1% and hit rate (percent) of ``data``'s queries
    against all its tiles, as :mod:`slicecli.retrieval.metrics` computes them."""
    from slicecli.retrieval.metrics import positive_ranks, recall_metrics

    if t_emb is None:
        t_emb = embed(model, data.tiles, view="tile")
    q_emb = embed(model, data.panos, view="pano")
    rank, rank_hit = positive_ranks(q_emb, t_emb, data.positive, data.semi)
    m = recall_metrics(rank, rank_hit, len(t_emb))
    m["median_rank"] = float(np.median(rank))
    return m, t_emb


# --------------------------------------------------------------------------------------------
# checkpoints

def load_retrieval_model(path, map_location="cpu"):
    """(RetrievalNet in eval mode, checkpoint dict). Strict: a file that is not a retrieval
    checkpoint of this network (a slice-net checkpoint, a random dict, another size) raises a
    one-line SlicecliError naming the file and the missing / unexpected / mismatched keys. A
    plain state_dict (also DDP ``module.``-prefixed) is read with the ``tiny`` config."""
    from slicecli.learned.checkpoint import check_state_dict, extract_state_dict, read_checkpoint

    obj = read_checkpoint(path, map_location)
    cfg = obj.get("config")
    if isinstance(cfg, dict) and cfg.get("kind") == KIND and isinstance(cfg.get("model"), dict):
        try:
            conf = RetrievalConf.from_dict(cfg["model"])
        except SlicecliError as exc:
            raise SlicecliError(f"bad config in retrieval checkpoint: {exc}", path=path) from None
    else:  # not ours, or a plain state_dict: the key check below says what does not fit
        conf = make_conf("tiny")
    sd = extract_state_dict(obj, path)
    model = make_model(conf)
    check_state_dict(model, sd, path, what=f"retrieval encoder ({conf.name})")
    model.load_state_dict(sd, strict=True)
    model.eval()
    return model, obj




# --------------------------------------------------------------------------------------------
# training

def main(root, cities, split, val_split, out, *, config="tiny", sets=None, resume=False, threads=None,
         progress=True, console=None, val_root=None, val_cities=None) -> dict:
    """Train (or continue) the retrieval encoder; returns the last epoch's metrics.

    Validation runs on ``val_split`` of the training ``cities``, or, with ``val_cities``, of
    those cities under ``val_root`` (default ``root``): a city the model never trains on.

    With ``resume`` the checkpoint ``out``'s config wins (only ``epochs`` may be raised)."""
    from slicecli.learned.checkpoint import read_checkpoint
    from slicecli.learned.trainer import set_deterministic

    _torch()  # a missing torch is a one-line error before anything else
    sets = dict(sets or {})
    ckpt = None
    if resume:
        if not Path(out).exists():
            raise SlicecliError("--resume: no checkpoint to resume from", path=out)
        ckpt = read_checkpoint(out)
        cfg = ckpt.get("config") or {}
        if cfg.get("kind") != KIND:
            raise SlicecliError("--resume: not a retrieval-encoder checkpoint", path=out)
        d = dict(cfg["model"])
        if "epochs" in sets:
            d["epochs"] = sets["epochs"]
        conf = RetrievalConf.from_dict(d)
        start_epoch = int(ckpt.get("epoch", -1)) + 1
    else:
        conf = make_conf(config, sets)
        start_epoch = 0
    set_deterministic(conf.seed, threads)
    root = Path(root)
    val_root = Path(val_root) if val_root else root
    val_cities = list(val_cities or [])
    for r, cs in ((root, cities), (val_root, val_cities)):
        for city in cs:
            if not (r / city).is_dir():
                raise SlicecliError(f"no city directory {city}", path=r)
    make_model(conf)  # refuses a non-runnable config before minutes of image decoding
    from rich.console import Console

    con = console or Console(stderr=True, highlight=False, soft_wrap=True)
    t_load = time.perf_counter()
    cache = {}
    train = build_data(root, cities, split, conf, limit=conf.limit, tile_cache=cache, progress=progress)
    val = None
    if val_split and str(val_split).lower() != "none":
        if val_cities:
            val = build_data(val_root, val_cities, val_split, conf, limit=conf.val_limit, progress=progress)
        else:
            val = build_data(root, cities, val_split, conf, limit=conf.val_limit, tile_cache=cache, progress=progress)
    con.print(f"loaded {len(train.panos)} training panoramas, {len(val.panos) if val else 0} validation panoramas, "
              f"{train.n_tiles} tiles in {time.perf_counter() - t_load:.0f} s")

    config_d = {"kind": KIND, "model": conf.to_dict(),
                "data": {"root": str(root), "cities": list(cities), "split": split, "val_split": val_split,
                         **({"val_root": str(val_root), "val_cities": val_cities} if val_cities else {}),
                         "panoramas": len(train.panos), "val_panoramas": len(val.panos) if val else 0,
                         "tiles": int(train.n_tiles)}}
    return fit(conf, train, val, out, ckpt=ckpt, start_epoch=start_epoch, config_d=config_d, progress=progress,
               console=con)


def fit(conf: RetrievalConf, train: RetrievalData, val, out, *, ckpt=None, start_epoch=0, config_d=None,
        progress=True, console=None) -> dict:
    """The training loop on pre-resized data (:func:`build_data`); a checkpoint every epoch."""
    from rich.console import Console

    from slicecli.learned.checkpoint import check_state_dict, extract_state_dict
    from slicecli.learned.trainer import end_epoch, training_progress

    torch = _torch()
    con = console or Console(stderr=True, highlight=False, soft_wrap=True)
    config_d = config_d or {"kind": KIND, "model": conf.to_dict()}
    torch.manual_seed(int(conf.seed))
    model = make_model(conf)
    optimizer = torch.optim.AdamW(model.parameters(), lr=conf.lr, weight_decay=conf.weight_decay)
    history = []
    if ckpt is not None:
        sd = extract_state_dict(ckpt, out)
        check_state_dict(model, sd, out, what="retrieval encoder")
        model.load_state_dict(sd)
        if ckpt.get("optimizer"):
            optimizer.load_state_dict(ckpt["optimizer"])
        else:
            con.print(f"{out}: no optimizer state, resuming with a fresh optimizer")
        history = list((ckpt.get("metrics") or {}).get("history", []))
    metrics = (ckpt or {}).get("metrics") or {}
    if start_epoch >= conf.epochs:
        return metrics
    near = gps_neighbours(train.xy, conf.gps_neighbours) if conf.gps_sampling and conf.gps_neighbours > 0 else None
    # epoch 0's batches (its RNG is (seed, 0)) fix the steps per epoch of the learning-rate schedule
    first = make_batches(len(train.panos), conf.batch_size, np.random.default_rng([int(conf.seed), 0]),
                         positives=train.positive, near=near)
    steps = len(first)
    bar, _ = training_progress(progress, con)
    try:
        if bar:
            bar.start()
            task = bar.add_task("train", total=(conf.epochs - start_epoch) * steps, info="")
        for epoch in range(start_epoch, conf.epochs):
            t0 = time.perf_counter()
            batches = first if epoch == 0 else make_batches(
                len(train.panos), conf.batch_size, np.random.default_rng([int(conf.seed), epoch]),
                positives=train.positive, near=near)
            losses = []
            for s, idx in enumerate(batches):
                for gr in optimizer.param_groups:
                    gr["lr"] = lr_at(conf, epoch * steps + s, steps)
                arng = np.random.default_rng([int(conf.seed), epoch, 1, s])
                pairs = [augment_pair(train.panos[i], train.tiles[train.positive[i]], conf, arng) for i in idx]
                loss = train_step(model, optimizer, np.stack([p for p, _ in pairs]), np.stack([t for _, t in pairs]),
                                  conf)
                losses.append(loss)
                if bar:
                    bar.update(task, advance=1, info=f"epoch {epoch + 1}/{conf.epochs} loss {loss:.3f}")
            train_m = {"loss": float(np.mean(losses)) if losses else float("nan"), "steps": len(losses),
                       "logit_scale": float(model.logit_scale.detach().exp())}
            val_m, fit_m = {}, {}
            if val is not None and ((epoch + 1) % conf.val_every == 0 or epoch + 1 == conf.epochs):
                val_m, t_emb = evaluate(model, val)
                fit_m, _ = evaluate(model, fit_subset(train, conf.fit_limit), t_emb if train.tiles is val.tiles else None)
            metrics = {"epoch": epoch, "train": {**train_m, **{f"fit_{k}": v for k, v in fit_m.items()}},
                       "val": val_m, "seconds": time.perf_counter() - t0, "parameters": n_parameters(model)}
            line = f"epoch {epoch + 1}/{conf.epochs}: loss {train_m['loss']:.4f}"
            if val_m:
                line += (f"; val R@1 {val_m['R@1']:.2f} R@5 {val_m['R@5']:.2f} R@10 {val_m['R@10']:.2f} "
                         f"R@1% {val_m['R@1%']:.2f} (of {val_m['tiles']} tiles); train R@1 {fit_m['R@1']:.2f} "
                         f"R@1% {fit_m['R@1%']:.2f}")
            metrics = end_epoch(out, model, optimizer, config_d, metrics, history, line, bar.console if bar else con)
    finally:
        if bar:
            bar.stop()
    return metrics
