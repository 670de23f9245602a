"""Image encoders for retrieval: a registry by name, one interface.

Every encoder has ``name``, ``dim``, ``fingerprint()`` (model + settings; an index built with
another fingerprint is refused) and

* ``encode_queries(paths, ids=None) -> (N, D) float32``, rows L2-normalised;
* ``encode_tiles(paths, ids=None) -> (M, D) float32``.

``ids`` default to the ids slicecli uses everywhere: a panorama's ``query_id`` is its panoid
(the part of ``<panoid>,<lat>,<lon>,.jpg`` before the first comma), a tile's ``ref_id`` is its file
name ``satellite_<lat>_<lon>.png``.

Encoders:

* ``polar`` -- training-free, see :class:`PolarEncoder`.
* ``precomputed`` -- embeddings from files (any external model), see :class:`PrecomputedEncoder`.
* ``sample4geo`` -- timm ``convnext_base`` with a public Sample4Geo checkpoint (SPEC 5.5),
  see :class:`Sample4GeoEncoder` (needs the optional extra ``learned``: torch and timm).
* ``learned`` -- a checkpoint of ``slicecli train retrieval`` (:mod:`slicecli.retrieval.learned`),
  see :class:`LearnedEncoder` (needs torch only).

Build one with :func:`make_encoder`.
"""

from __future__ import annotations

import contextlib
import hashlib
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.formats import file_digest
from slicecli.learned.runtime import imagenet_tensor, resolve_device


@dataclass
class EncoderContext:
    """Facts about the dataset an encoder may need: tile size (px) and its metres per pixel,
    camera height above the ground (m)."""

    tile_size: int = 640
    meters_per_pixel: float = 0.111262
    camera_height_m: float = 2.5


def query_id_of(path) -> str:
    name = Path(path).name
    return name.split(",", 1)[0] if "," in name else Path(path).stem


def tile_id_of(path) -> str:
    return Path(path).name


def l2_normalise(x, *, what="embeddings", path=None) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    n = np.linalg.norm(x, axis=1, keepdims=True)
    bad = ~(np.isfinite(n[:, 0]) & (n[:, 0] > 0))
    if bad.any():
        raise SlicecliError(f"{int(bad.sum())} of {len(x)} {what} are zero or not finite "
                            f"(first row {int(np.flatnonzero(bad)[0])})", path=path)
    return np.ascontiguousarray(x / n, dtype=np.float32)


@contextlib.contextmanager
def progress_bar(desc: str, total: int, enabled: bool = True):
    """A rich progress bar on stderr; yields ``advance(n)``."""
    if not enabled or total <= 0:
        yield lambda n=1: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeRemainingColumn(), console=Console(stderr=True), transient=False) as bar:
        task = bar.add_task(desc, total=total)
        yield lambda n=1: bar.advance(task, n)


def read_rgb(path) -> np.ndarray:
    """(H, W, 3) uint8 RGB; a one-line error naming the file if it cannot be decoded."""
    import cv2

    from slicecli.images import read_image

    return cv2.cvtColor(read_image(path, "image"), cv2.COLOR_BGR2RGB)


class Encoder:
    """Base class. Subclasses set ``name`` and ``dim`` and implement the two encode methods."""

    name = "base"
    dim = 0
    progress = True

    def fingerprint(self) -> str:  # pragma: no cover - abstract
        raise NotImplementedError

    def encode_queries(self, paths, ids=None) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def encode_tiles(self, paths, ids=None) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


# --------------------------------------------------------------------------------------------
# polar: training-free

@dataclass
class PolarSettings:
    """Settings of :class:`PolarEncoder` (all part of its fingerprint).

    n_radii, n_azimuths: descriptor grid (rings x sectors); r_min_m, r_max_m: ground radii
    covered (m; r_max_m <= 0 = the tile's inscribed circle); ring_spacing: "linear" | "log";
    w_*: weights of the feature maps (lightness, saturation, greenness, the two
    chromaticities together, gradient energy; 0 drops a map); fine: samples per cell side;
    tile_offsets: a tile's descriptor is the mean of the descriptors around a tile_offsets x
    tile_offsets grid of centres spaced offset_frac x the tile size (1 = the centre only): the
    camera may stand anywhere in the positive's central quarter.
    The defaults were chosen on two seeds of the synthetic ``sample`` preset (96 queries).
    """

    n_radii: int = 2
    n_azimuths: int = 16
    r_min_m: float = 1.0
    r_max_m: float = 0.0
    ring_spacing: str = "linear"
    w_lightness: float = 0.5
    w_saturation: float = 1.0
    w_green: float = 1.0
    w_chroma: float = 0.5
    w_gradient: float = 0.0
    fine: int = 8
    tile_offsets: int = 1
    offset_frac: float = 0.125

    @classmethod
    def from_dict(cls, d):
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SlicecliError(f"unknown polar encoder setting(s) {', '.join(unknown)}; "
                                f"known: {', '.join(sorted(known))}")
        s = cls(**d)
        if s.n_radii < 1 or s.n_azimuths < 4 or s.fine < 1:
            raise SlicecliError("polar encoder: n_radii >= 1, n_azimuths >= 4, fine >= 1 required")
        if not any(getattr(s, f.name) > 0 for f in fields(cls) if f.name.startswith("w_")):
            raise SlicecliError("polar encoder: at least one feature weight w_* must be > 0")
        if s.ring_spacing not in ("linear", "log"):
            raise SlicecliError(f"polar encoder: ring_spacing must be linear or log, got {s.ring_spacing!r}")
        return s


class PolarEncoder(Encoder):
    """Training-free cross-view descriptor on a shared polar ground grid.

    Both views are resampled onto the same (radius, azimuth) grid of the ground around the
    camera / tile centre: rows = ground radius ``r`` (m), columns = azimuth, column ``i`` of
    ``A`` looking at ``360 (i + 0.5 - A/2) / A`` deg (the panorama's column convention, so a
    north-aligned panorama and a north-up tile line up column for column).

    * Tile: pixel ``(S/2 + r sin a / mpp, S/2 - r cos a / mpp)``.
    * Panorama (ground half only): the ground point at distance ``r`` is seen at elevation
      ``-atan(h / r)`` (camera height ``h``), i.e. row ``v = (90 + atan(h/r)) H / 180 - 0.5``,
      column ``u = W/2 + a W / 360``.

    Each grid cell holds colour (chromaticity and lightness) means and a gradient energy,
    averaged over a finer sub-grid. Each feature map is mean-centred and scaled to unit variance
    over the grid, weighted, flattened and L2-normalised: the inner product of two descriptors is
    a correlation of the two ground layouts.
    """

    name = "polar"

    def __init__(self, context: EncoderContext | None = None, settings: PolarSettings | None = None):
        self.ctx = context or EncoderContext()
        self.s = settings or PolarSettings()
        self.dim = self.s.n_radii * self.s.n_azimuths * self._n_features()

    def _weights(self):
        s = self.s
        w = [("lightness", s.w_lightness), ("saturation", s.w_saturation), ("green", s.w_green),
             ("chroma_r", s.w_chroma), ("chroma_b", s.w_chroma), ("gradient", s.w_gradient)]
        return [(k, v) for k, v in w if v > 0]

    def _n_features(self) -> int:
        return len(self._weights())

    def _radii(self) -> np.ndarray:
        """Fine ground radii (m), ``n_radii * fine`` of them, cell by cell."""
        s = self.s
        r1 = s.r_max_m if s.r_max_m > 0 else 0.5 * self.ctx.tile_size * self.ctx.meters_per_pixel
        r0 = min(max(s.r_min_m, 0.1), 0.99 * r1)
        n = s.n_radii * s.fine
        t = (np.arange(n) + 0.5) / n
        return r0 * (r1 / r0) ** t if s.ring_spacing == "log" else r0 + (r1 - r0) * t

    def _azimuths(self) -> np.ndarray:
        n = self.s.n_azimuths * self.s.fine
        return 360.0 * ((np.arange(n) + 0.5) / n - 0.5)

    def fingerprint(self) -> str:
        s = self.s
        w = ",".join(f"{k}={v:g}" for k, v in self._weights())
        return (f"polar-v2:grid={s.n_radii}x{s.n_azimuths}:fine={s.fine}:"
                f"r={s.r_min_m:g}-{s.r_max_m:g}:{s.ring_spacing}:{w}:"
                + (f"offsets={s.tile_offsets}x{s.offset_frac:g}:" if s.tile_offsets > 1 else "")
                + f"tile={self.ctx.tile_size}@{self.ctx.meters_per_pixel:g}m:h={self.ctx.camera_height_m:g}m")

    # -- sampling -------------------------------------------------------------------------

    def tile_polar(self, img: np.ndarray, offset=(0.0, 0.0)) -> np.ndarray:
        """(n_radii*fine, n_azimuths*fine, 3) float32 polar resampling of an RGB tile around
        its centre moved by ``offset`` (px, x east, y south)."""
        import cv2

        size = img.shape[0]
        mpp = self.ctx.meters_per_pixel * self.ctx.tile_size / size  # another stored size: rescale
        r = self._radii()[:, None] / mpp
        a = np.radians(self._azimuths())[None, :]
        sigma = max(0.5, 0.4 * 2 * np.pi * float(r.max()) / a.shape[1])  # ~ one fine azimuth step at r_max
        f = img.astype(np.float32)
        f = cv2.GaussianBlur(f, (0, 0), sigma)
        mx = (size / 2 + offset[0] + r * np.sin(a)).astype(np.float32)
        my = (size / 2 + offset[1] - r * np.cos(a)).astype(np.float32)
        return cv2.remap(f, mx - 0.5, my - 0.5, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)

    def pano_polar(self, img: np.ndarray) -> np.ndarray:
        """(n_radii*fine, n_azimuths*fine, 3) float32 ground-plane resampling of a panorama."""
        import cv2

        h, w = img.shape[:2]
        na = self.s.n_azimuths * self.s.fine
        # anti-alias: shrink the panorama so that ~2 columns fall in a fine azimuth step
        scale = min(1.0, 2.0 * na / w)
        f = img.astype(np.float32)
        if scale < 1.0:
            f = cv2.resize(f, (max(8, round(w * scale)), max(4, round(h * scale))), interpolation=cv2.INTER_AREA)
        hh, ww = f.shape[:2]
        r = self._radii()[:, None]
        a = self._azimuths()[None, :]
        elev = -np.degrees(np.arctan2(self.ctx.camera_height_m, r))
        v = (90.0 - elev) * hh / 180.0 - 0.5
        u = ww / 2.0 + a * ww / 360.0 - 0.5
        mx = np.broadcast_to(u, (r.shape[0], a.shape[1])).astype(np.float32) % ww
        my = np.broadcast_to(v, (r.shape[0], a.shape[1])).astype(np.float32)
        return cv2.remap(f, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)

    def describe(self, polar: np.ndarray) -> np.ndarray:
        """Descriptor (dim,) float32 of a fine polar image."""
        s = self.s
        p = polar.astype(np.float32) / 255.0
        maps = {}
        lum = p.mean(axis=2)
        for k, _ in self._weights():
            if k == "lightness":
                maps[k] = lum
            elif k == "saturation":
                mx, mn = p.max(axis=2), p.min(axis=2)
                maps[k] = (mx - mn) / (mx + 1e-3)
            elif k == "green":
                maps[k] = p[..., 1] - 0.5 * (p[..., 0] + p[..., 2])
            elif k in ("chroma_r", "chroma_b"):
                maps[k] = p[..., 0 if k == "chroma_r" else 2] / (p.sum(axis=2) + 1e-3)
            else:
                gy = np.diff(lum, axis=0, append=lum[-1:])
                gx = np.diff(lum, axis=1, append=lum[:, :1])
                maps[k] = np.sqrt(gx * gx + gy * gy)
        feats = [maps[k] for k, _ in self._weights()]
        weights = [w for _, w in self._weights()]
        f = s.fine
        out = []
        for m, wgt in zip(feats, weights):
            c = m.reshape(s.n_radii, f, s.n_azimuths, f).mean(axis=(1, 3))
            c = c - c.mean()
            sd = c.std()
            out.append(wgt * c / (sd + 1e-6))
        return np.concatenate([o.ravel() for o in out]).astype(np.float32)

    def _encode(self, paths, sampler, desc):
        paths = list(paths)
        out = np.empty((len(paths), self.dim), np.float32)
        with progress_bar(desc, len(paths), self.progress) as adv:
            for i, p in enumerate(paths):
                out[i] = self.describe(sampler(read_rgb(p)))
                adv(1)
        return _normalise_rows(out, paths)

    def encode_queries(self, paths, ids=None):
        return self._encode(paths, self.pano_polar, "polar: panoramas")

    def tile_descriptor(self, img: np.ndarray) -> np.ndarray:
        n = self.s.tile_offsets
        if n <= 1:
            return self.describe(self.tile_polar(img))
        step = self.s.offset_frac * img.shape[0]
        offs = (np.arange(n) - (n - 1) / 2) * step
        d = [self.describe(self.tile_polar(img, (ox, oy))) for oy in offs for ox in offs]
        return np.mean(d, axis=0)

    def encode_tiles(self, paths, ids=None):
        paths = list(paths)
        out = np.empty((len(paths), self.dim), np.float32)
        with progress_bar("polar: tiles", len(paths), self.progress) as adv:
            for i, p in enumerate(paths):
                out[i] = self.tile_descriptor(read_rgb(p))
                adv(1)
        return _normalise_rows(out, paths)


def _normalise_rows(x, paths):
    n = np.linalg.norm(x, axis=1, keepdims=True)
    flat = ~(n[:, 0] > 1e-12)
    x = np.where(flat[:, None], 0.0, x / np.where(flat, 1.0, n[:, 0])[:, None]).astype(np.float32)
    if flat.any():  # a uniform image has no layout: a zero descriptor would score 0 with everything
        x[flat, 0] = 1.0
    return np.ascontiguousarray(x)


# --------------------------------------------------------------------------------------------
# precomputed

class PrecomputedEncoder(Encoder):
    """Embeddings computed elsewhere: a directory with ``queries.npy`` (N, D), ``query_ids.txt``
    (N lines), ``tiles.npy`` (M, D), ``tile_ids.txt`` (M lines).

    Query ids are panoids (or panorama file names, which are reduced to their panoid); tile ids
    are tile file names (``.png`` optional). Rows are L2-normalised on load.
    """

    name = "precomputed"
    FILES = ("queries.npy", "query_ids.txt", "tiles.npy", "tile_ids.txt")

    def __init__(self, weights):
        if weights is None:
            raise SlicecliError("encoder 'precomputed' needs --weights DIR with " + ", ".join(self.FILES))
        self.dir = Path(weights)
        if not self.dir.is_dir():
            raise SlicecliError("--weights for encoder 'precomputed' must be a directory holding "
                                + ", ".join(self.FILES), path=self.dir)
        missing = [f for f in self.FILES if not (self.dir / f).exists()]
        if missing:
            raise SlicecliError(f"missing {', '.join(missing)} (need {', '.join(self.FILES)})", path=self.dir)
        self._q = self._load("queries.npy", "query_ids.txt", query=True)
        self._t = self._load("tiles.npy", "tile_ids.txt", query=False)
        if self._q[0].shape[1] != self._t[0].shape[1]:
            raise SlicecliError(f"queries.npy has dim {self._q[0].shape[1]}, tiles.npy has dim "
                                f"{self._t[0].shape[1]}: query and tile embeddings must share one space",
                                path=self.dir)
        self.dim = int(self._t[0].shape[1])
        h = hashlib.sha256()
        for f in ("tiles.npy", "tile_ids.txt"):
            h.update((self.dir / f).read_bytes())
        self._digest = h.hexdigest()[:16]

    def _load(self, npy, ids_txt, *, query):
        p = self.dir / npy
        from slicecli.formats import load_npy

        arr = load_npy(p)
        if arr.ndim != 2 or arr.shape[1] < 1:
            raise SlicecliError(f"expected a 2-D (count, dim) array, got shape {arr.shape}", path=p)
        if not np.issubdtype(arr.dtype, np.number):
            raise SlicecliError(f"expected numbers, got dtype {arr.dtype}", path=p)
        ip = self.dir / ids_txt
        try:
            ids = [t.strip() for t in ip.read_text(encoding="utf-8-sig").splitlines() if t.strip()]
        except UnicodeDecodeError:
            raise SlicecliError("not UTF-8 text", path=ip) from None
        if len(ids) != len(arr):
            raise SlicecliError(f"{len(ids)} ids but {npy} has {len(arr)} rows", path=ip)
        key = query_id_of if query else (lambda s: s if s.endswith(".png") else s + ".png")
        ids = [key(i) for i in ids]
        seen = {}
        for n, i in enumerate(ids, start=1):
            if i in seen:
                raise SlicecliError(f"duplicate id {i!r} (lines {seen[i]} and {n})", path=ip)
            seen[i] = n
        emb = l2_normalise(arr, what=f"rows of {npy}", path=p)
        return emb, {i: n for n, i in enumerate(ids)}, ip

    def fingerprint(self) -> str:
        return f"precomputed:dim={self.dim}:tiles-sha256={self._digest}"

    def _pick(self, table, ids, what):
        emb, pos, ip = table
        missing = [i for i in ids if i not in pos]
        if missing:
            raise SlicecliError(f"{len(missing)} of {len(ids)} {what} have no embedding "
                                f"(first: {', '.join(missing[:3])})", path=ip)
        return emb[[pos[i] for i in ids]]

    def encode_queries(self, paths, ids=None):
        ids = [query_id_of(p) for p in paths] if ids is None else list(ids)
        return self._pick(self._q, ids, "queries")

    def encode_tiles(self, paths, ids=None):
        ids = [tile_id_of(p) for p in paths] if ids is None else list(ids)
        return self._pick(self._t, [i if i.endswith(".png") else i + ".png" for i in ids], "tiles")


# --------------------------------------------------------------------------------------------
# sample4geo



def check_state_dict(model_keys_shapes: dict, state_dict: dict, *, prefix: str = "model.",
                     allowed_extra=("logit_scale",)):
    """Compare checkpoint keys (``prefix`` + model key) with the model's.

    model_keys_shapes: {model key: shape tuple}. Returns ``(missing, unexpected, mismatched)``:
    model keys absent from the checkpoint, checkpoint keys the model does not have (except
    ``allowed_extra``), and ``(key, checkpoint shape, model shape)`` of keys of another shape.
    """
    ck = {}
    for k, v in state_dict.items():
        if k in allowed_extra:
            continue
        ck[k] = tuple(getattr(v, "shape", ()))
    want = {prefix + k: tuple(s) for k, s in model_keys_shapes.items()}
    missing = sorted(k for k in want if k not in ck)
    unexpected = sorted(k for k in ck if k not in want)
    mismatched = sorted((k, ck[k], want[k]) for k in want if k in ck and ck[k] != want[k])
    return missing, unexpected, mismatched


def key_report(missing, unexpected, mismatched, *, show: int = 5) -> str:
    """A one-line readable summary of :func:`check_state_dict`'s result ('' when it fits)."""
    def few(items):
        items = list(items)
        more = f", ... (+{len(items) - show})" if len(items) > show else ""
        return ", ".join(items[:show]) + more

    parts = []
    if missing:
        parts.append(f"{len(missing)} missing key(s): {few(missing)}")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected key(s): {few(unexpected)}")
    if mismatched:
        parts.append(f"{len(mismatched)} shape mismatch(es): "
                     + few(f"{k} {list(a)} vs model {list(b)}" for k, a, b in mismatched))
    return "; ".join(parts)


def unwrap_state_dict(obj, path=None) -> dict:
    """The tensor dict of a loaded checkpoint: a plain state_dict, or one under 'state_dict' /
    'model_state_dict'; a DDP 'module.' prefix is removed."""
    if isinstance(obj, dict):
        for k in ("state_dict", "model_state_dict"):
            if k in obj and isinstance(obj[k], dict):
                obj = obj[k]
                break
    if not isinstance(obj, dict) or not obj or not all(isinstance(k, str) for k in obj):
        raise SlicecliError("checkpoint is not a state_dict (a dict of named tensors)", path=path)
    if all(k.startswith("module.") for k in obj):
        obj = {k[len("module."):]: v for k, v in obj.items()}
    return obj


def load_strict(model, state_dict: dict, *, prefix: str = "model.", path=None, what="timm convnext_base"):
    """Load ``state_dict`` (keys ``prefix`` + model keys, plus ``logit_scale``) into ``model``
    after a strict key and shape check; a mismatch raises a one-line SlicecliError listing the
    missing, unexpected and mismatched keys (never a silent ``strict=False``)."""
    own = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    missing, unexpected, mismatched = check_state_dict(own, state_dict, prefix=prefix)
    if missing or unexpected or mismatched:
        hint = ""
        if missing and len(missing) == len(own):
            sample = ", ".join(sorted(state_dict)[:3])
            hint = f" (no key starts with {prefix!r}; the file's keys look like: {sample})"
        raise SlicecliError(f"checkpoint does not fit {what}: "
                            f"{key_report(missing, unexpected, mismatched)}{hint}", path=path)
    sub = {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}
    model.load_state_dict(sub, strict=True)
    return model


def _import_timm():
    try:
        import timm
    except ImportError as exc:
        if getattr(exc, "name", None) not in (None, "timm"):  # timm is there, one of its imports is not
            raise SlicecliError(f"timm is installed but cannot be imported ({exc}); timm >= 0.9 imports "
                                "torchvision: install the torchvision build matching your torch") from None
        raise SlicecliError(f"encoder 'sample4geo' needs timm ({exc}): pip install timm "
                            "(or the optional extra: pip install 'slicecli[learned]')") from None
    return timm


class Sample4GeoEncoder(Encoder):
    """Sample4Geo (VIGOR) ConvNeXt-Base: one backbone for both views, 1024-d, L2-normalised.

    Satellite tiles resized to 384 x 384, panoramas to 384 x 768 (H x W), ImageNet
    normalisation, batched; fp16 autocast on a GPU. ``model_factory`` (tests) replaces
    ``timm.create_model('convnext_base', pretrained=False, num_classes=0)``.
    """

    name = "sample4geo"
    dim = 1024
    SAT_SIZE = (384, 384)
    GROUND_SIZE = (384, 768)

    def __init__(self, weights, *, device: str = "auto", batch_size: int = 32, model_factory=None,
                 fp16: bool | None = None):
        if weights is None:
            raise SlicecliError("encoder 'sample4geo' needs --weights CHECKPOINT.pth (a Sample4Geo VIGOR state_dict)")
        self.path = Path(weights)
        if not self.path.is_file():
            raise SlicecliError("Sample4Geo checkpoint not found", path=self.path)
        try:
            import torch
        except ImportError as exc:
            raise SlicecliError(f"encoder 'sample4geo' needs torch ({exc}): pip install 'slicecli[learned]'") from None
        if model_factory is None:
            timm = _import_timm()
            model_factory = lambda: timm.create_model("convnext_base", pretrained=False, num_classes=0)  # noqa: E731
        self.device = resolve_device(device)
        self.fp16 = (self.device.startswith("cuda")) if fp16 is None else bool(fp16)
        self.batch_size = int(batch_size)
        try:
            sd = torch.load(self.path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises many kinds here
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise SlicecliError(f"cannot load checkpoint ({msg[:200]})", path=self.path) from None
        sd = unwrap_state_dict(sd, self.path)
        model = model_factory()
        load_strict(model, sd, path=self.path)
        self.model = model.to(self.device).eval()
        with torch.no_grad():
            probe = self.model(torch.zeros(1, 3, 64, 64, device=self.device))
        self.dim = int(probe.shape[-1])
        h = hashlib.sha256()
        with open(self.path, "rb") as fh:
            h.update(fh.read(1 << 20))
        h.update(str(self.path.stat().st_size).encode())
        self._digest = h.hexdigest()[:16]

    def fingerprint(self) -> str:
        return (f"sample4geo:convnext_base:dim={self.dim}:ckpt-sha256-1MiB={self._digest}:"
                f"sat={self.SAT_SIZE[0]}x{self.SAT_SIZE[1]}:ground={self.GROUND_SIZE[0]}x{self.GROUND_SIZE[1]}:"
                f"{'fp16' if self.fp16 else 'fp32'}")

    def _prep(self, path, size):
        import cv2

        img = read_rgb(path)
        img = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_AREA
                         if img.shape[0] > size[0] else cv2.INTER_LINEAR)
        return imagenet_tensor(img[None])[0].numpy()

    def _encode(self, paths, size, desc):
        import torch
        from concurrent.futures import ThreadPoolExecutor

        paths = list(paths)
        out = np.empty((len(paths), self.dim), np.float32)
        with progress_bar(desc, len(paths), self.progress) as adv, ThreadPoolExecutor(4) as pool:
            batches = [paths[i:i + self.batch_size] for i in range(0, len(paths), self.batch_size)]
            nxt = pool.map(lambda b: np.stack([self._prep(p, size) for p in b]), batches)
            a = 0
            for arr in nxt:
                x = torch.from_numpy(arr).to(self.device)
                with torch.no_grad(), torch.autocast(device_type="cuda" if self.device.startswith("cuda") else "cpu",
                                                     dtype=torch.float16, enabled=self.fp16):
                    y = self.model(x)
                y = torch.nn.functional.normalize(y.float(), dim=-1)
                out[a:a + len(arr)] = y.cpu().numpy()
                a += len(arr)
                adv(len(arr))
        return out

    def encode_queries(self, paths, ids=None):
        return self._encode(paths, self.GROUND_SIZE, "sample4geo: panoramas")

    def encode_tiles(self, paths, ids=None):
        return self._encode(paths, self.SAT_SIZE, "sample4geo: tiles")


# --------------------------------------------------------------------------------------------
# learned (slicecli train retrieval)

class LearnedEncoder(Encoder):
    """A retrieval encoder trained by ``slicecli train retrieval`` (one backbone for both views,
    :mod:`slicecli.retrieval.learned`).

    Panoramas are resized to the checkpoint's ``pano_size`` (H x W), tiles to ``tile_size``
    squared, by the same resize the trainer used; batches of ``batch_size`` images; rows are
    L2-normalised, (N, dim) float32. Loading is strict (a wrong file is a one-line error listing
    missing / unexpected / mismatched keys); DDP ``module.`` prefixes are accepted. The
    fingerprint holds the SHA-256 of the whole checkpoint file, so an index built with any
    other weights is refused.
    """

    name = "learned"

    def __init__(self, weights, *, device: str = "cpu", batch_size: int = 64, threads: int | None = None):
        if weights is None:
            raise SlicecliError("encoder 'learned' needs --weights W.pt (a checkpoint of slicecli train retrieval)")
        self.path = Path(weights)
        if not self.path.is_file():
            raise SlicecliError("retrieval checkpoint not found", path=self.path)
        from slicecli.retrieval import learned as lr

        torch = lr._torch()
        if threads:
            torch.set_num_threads(int(threads))
        self.model, _ = lr.load_retrieval_model(self.path)
        self.device = resolve_device(device)
        self.model.to(self.device)
        self.conf = self.model.conf
        self.dim = int(self.conf.dim)
        self.batch_size = max(1, int(batch_size))
        self._digest = file_digest(self.path)

    def fingerprint(self) -> str:
        c = self.conf
        return (f"learned:{c.name}:{c.backbone}:dim={self.dim}:ckpt-sha256={self._digest}:"
                f"ground={c.pano_size[0]}x{c.pano_size[1]}:sat={c.tile_size}x{c.tile_size}")

    def _encode(self, paths, size, desc, view):
        import torch

        from slicecli.retrieval import learned as lr

        paths = list(paths)
        out = np.empty((len(paths), self.dim), np.float32)
        self.model.eval()
        with progress_bar(desc, len(paths), self.progress) as adv, torch.no_grad():
            for a in range(0, len(paths), self.batch_size):
                chunk = paths[a:a + self.batch_size]
                x = imagenet_tensor(np.stack([lr.resize_rgb(read_rgb(p), size) for p in chunk])).to(self.device)
                out[a:a + len(chunk)] = self.model(x, view).float().cpu().numpy()
                adv(len(chunk))
        return l2_normalise(out, what="learned embeddings", path=self.path)

    def encode_queries(self, paths, ids=None):
        return self._encode(paths, self.conf.pano_size, "learned: panoramas", "pano")

    def encode_tiles(self, paths, ids=None):
        return self._encode(paths, (self.conf.tile_size, self.conf.tile_size), "learned: tiles", "tile")


# --------------------------------------------------------------------------------------------
# registry

ENCODERS = ("polar", "precomputed", "sample4geo", "learned")


def _known_options(options: dict, known: set, what: str) -> dict:
    """``options`` if every key is in ``known``, else a one-line error listing both."""
    unknown = sorted(set(options) - known)
    if unknown:
        raise SlicecliError(f"unknown {what} setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    return options


def make_encoder(name: str, *, weights=None, context: EncoderContext | None = None, options: dict | None = None,
                 progress: bool = True) -> Encoder:
    """Encoder ``name`` (one of :data:`ENCODERS`). ``options``: encoder settings (polar:
    :class:`PolarSettings` fields; sample4geo: device, batch_size, fp16; learned: device,
    batch_size, threads)."""
    options = dict(options or {})
    if name == "polar":
        if weights is not None:
            raise SlicecliError("encoder 'polar' is training-free and takes no --weights")
        enc = PolarEncoder(context, PolarSettings.from_dict(options))
    elif name == "precomputed":
        if options:
            raise SlicecliError(f"encoder 'precomputed' takes no settings (got {', '.join(sorted(options))})")
        enc = PrecomputedEncoder(weights)
    elif name == "sample4geo":
        enc = Sample4GeoEncoder(weights, **_known_options(options, {"device", "batch_size", "fp16"}, "sample4geo"))
    elif name == "learned":
        enc = LearnedEncoder(weights, **_known_options(options, {"device", "batch_size", "threads"}, "learned-encoder"))
    else:
        raise SlicecliError(f"unknown encoder {name!r}; choose one of {', '.join(ENCODERS)}")
    enc.progress = progress
    return enc
