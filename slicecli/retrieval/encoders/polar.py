"""The ``polar`` encoder: training-free, both views resampled onto one polar ground grid
(:class:`PolarEncoder`, settings :class:`PolarSettings`)."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from slicecli.config import check_keys
from slicecli.errors import SlicecliError
from slicecli.retrieval.encoders.base import Encoder, EncoderContext
from slicecli.retrieval.imageio import progress_bar, read_rgb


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
        s = cls(**check_keys(cls, d, "polar encoder"))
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
