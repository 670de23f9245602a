"""``bev``: training-free slice pose estimation by bird's-eye-view template matching.

Each slice's ground pixels are projected to a bird's-eye view with the known camera height and
pitch (flat-ground assumption: everything below the horizon is taken for ground, so nearby
facades and cars smear, as they would for any homography-based method). That view is matched
against the aerial tile over every camera position and a window of headings around the prior,
by normalised cross-correlation:

* both images are locally normalised (a Gaussian window of ``norm_sigma_m``: zero mean, unit
  variance), which also absorbs the lighting and colour change between the two captures;
* the template (masked to the slice's ground footprint) is made zero-mean and unit-norm under
  its mask, so the score ``sum(T * I) / sqrt(n_mask)`` is ~1 for a perfect match and ~0 for noise;
* coarse-to-fine: all headings of the coarse grid are matched at once with batched FFTs
  (``heading_step`` apart), then the best pose is refined by direct evaluation at halved heading
  steps and +-1 px, and a parabola through the peak gives sub-pixel positions.

The slice's scene point is the centroid of its matched ground footprint: the camera estimate
plus the footprint centroid, rotated to the matched heading. The single-shot baseline uses the
same matcher on the whole 360-degree ground view (one disc-shaped template).

Units: tile px for positions, deg for angles, m for ``*_m`` settings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import lru_cache

import numpy as np

from slicecli.errors import SlicecliError


@dataclass(frozen=True)
class BevConf:
    """Settings of the bev matcher (units in the names)."""

    range_m: float = 20.0  # ground taken into the BEV, horizontal distance from the camera
    min_range_m: float = 1.0  # the camera's own footprint (car, pole) is left out
    res_m: float = 0.5  # matching resolution, m per BEV/tile cell
    heading_step_deg: float = 15.0  # coarse heading grid
    refine_levels: int = 3  # heading step halvings around the coarse best
    norm_sigma_m: float = 3.0  # local normalisation window
    channels: str = "lab"  # "gray" or "lab" (luminance + 2 chroma)

    @classmethod
    def from_dict(cls, d):
        d = dict(d or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SlicecliError(f"unknown bev setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        conf = cls(**d)
        if conf.channels not in ("gray", "lab"):
            raise SlicecliError(f"bev: channels must be 'gray' or 'lab', got {conf.channels!r}")
        return conf


# --------------------------------------------------------------------------------------------
# images -> feature channels
def _channels(img_u8, mode):
    """(H, W, 3) uint8 BGR -> (C, H, W) float32 (C = 1 or 3)."""
    import cv2

    if mode == "gray":
        return cv2.cvtColor(img_u8, cv2.COLOR_BGR2GRAY).astype(np.float32)[None] / 255.0
    lab = cv2.cvtColor(img_u8, cv2.COLOR_BGR2LAB).astype(np.float32) / 255.0
    return np.ascontiguousarray(lab.transpose(2, 0, 1))


def _local_normalise(x, mask, sigma_px):
    """Zero local mean, unit local variance under ``mask`` (normalised convolution).

    x: (C, H, W); mask: (H, W) float (1 = valid). Invalid cells come out 0.
    """
    import cv2

    k = int(2 * math.ceil(3 * sigma_px) + 1)
    blur = lambda a: cv2.GaussianBlur(a, (k, k), sigma_px, borderType=cv2.BORDER_CONSTANT)  # noqa: E731
    w = blur(mask) + 1e-6
    out = np.empty_like(x)
    for c in range(x.shape[0]):
        mu = blur(x[c] * mask) / w
        d = (x[c] - mu) * mask
        var = blur(d * d) / w
        out[c] = d / np.sqrt(var + 1e-4)
    return out


# --------------------------------------------------------------------------------------------
# geometry of the BEV grid (camera at the centre cell, local frame looking north = -y)
@lru_cache(maxsize=16)
def _grid(range_px: int, res_m: float):
    r = np.arange(-range_px, range_px + 1, dtype=np.float64) * res_m
    e = np.broadcast_to(r[None, :], (r.size, r.size))  # east, m
    nth = np.broadcast_to(-r[:, None], (r.size, r.size))  # north, m (row index grows south)
    return e, nth


def _ground_dirs(range_px, res_m, cam_h):
    e, n = _grid(range_px, res_m)
    dist = np.hypot(e, n)
    az = np.degrees(np.arctan2(e, n))  # relative to north of the local frame
    elev = -np.degrees(np.arctan2(cam_h, np.maximum(dist, 1e-9)))
    return dist, az, elev


@lru_cache(maxsize=16)
def slice_bev_maps(range_px: int, res_m: float, cam_h: float, size: int, hfov: float, vfov: float,
                   pitch: float, min_range_m: float):
    """remap tables from a slice image to its BEV (slice looking north), and the footprint mask.

    Returns ``(map_x, map_y, mask)`` of shape (2R+1, 2R+1); mask 1 where the ground cell is
    seen by the slice within [min_range, range].
    """
    dist, az, elev = _ground_dirs(range_px, res_m, cam_h)
    b, ep, p = np.radians(az), np.radians(elev), math.radians(pitch)
    xr = np.sin(b) * np.cos(ep)
    up = np.sin(ep)
    fw = np.cos(b) * np.cos(ep)
    yu = up * math.cos(p) + fw * math.sin(p)  # undo the pitch (rotation about the right axis)
    zf = fw * math.cos(p) - up * math.sin(p)
    fx = (size / 2.0) / math.tan(math.radians(hfov) / 2.0)
    fy = (size / 2.0) / math.tan(math.radians(vfov) / 2.0)
    zs = np.where(zf > 1e-6, zf, 1.0)
    c = fx * xr / zs + (size - 1) / 2.0
    r = -fy * yu / zs + (size - 1) / 2.0
    ok = (zf > 1e-6) & (c >= 0) & (c <= size - 1) & (r >= 0) & (r <= size - 1)
    ok &= (dist <= range_px * res_m) & (dist >= min_range_m)
    mx = np.where(ok, c, -1).astype(np.float32)
    my = np.where(ok, r, -1).astype(np.float32)
    return mx, my, ok.astype(np.float32)


@lru_cache(maxsize=16)
def pano_bev_maps(range_px: int, res_m: float, cam_h: float, W: int, H: int, min_range_m: float):
    """remap tables from an equirectangular panorama (centre column = local north) to its
    360-degree BEV; the mask is the ground disc within [min_range, range]."""
    dist, az, elev = _ground_dirs(range_px, res_m, cam_h)
    u = np.mod(W / 2.0 + W * az / 360.0, W) + 1.0  # +1: padded with one wrapped column
    v = (90.0 - elev) * H / 180.0 - 0.5
    ok = (dist <= range_px * res_m) & (dist >= min_range_m)
    return (np.where(ok, u, -1).astype(np.float32), np.where(ok, v, -1).astype(np.float32),
            ok.astype(np.float32))


# --------------------------------------------------------------------------------------------
@dataclass
class TileFeatures:
    feat: np.ndarray  # (C, Sc, Sc) locally normalised tile at the matching resolution
    padded: np.ndarray  # (C, Sc + 2R, Sc + 2R), zero border
    fft: np.ndarray  # rfft2 of padded at (N, N)
    N: int
    scale: float  # tile px per matching cell
    size: int  # tile size, px


class BevMatcher:
    """Matches BEV templates against a tile. One instance per (conf, tile m/px)."""

    def __init__(self, conf: BevConf, meters_per_pixel: float, cam_height_m: float):
        self.conf = conf
        self.mpp = float(meters_per_pixel)
        self.cam_h = float(cam_height_m)
        self.R = int(math.ceil(conf.range_m / conf.res_m))
        self.sigma = conf.norm_sigma_m / conf.res_m

    # --- tile ------------------------------------------------------------------------------
    def tile_features(self, tile_u8) -> TileFeatures:
        import cv2
        from scipy import fft as sfft

        S = tile_u8.shape[0]
        if tile_u8.ndim != 3 or tile_u8.shape[1] != S or tile_u8.shape[2] != 3:
            raise ValueError(f"tile must be a square (S, S, 3) image, got {tile_u8.shape}")
        scale = self.conf.res_m / self.mpp
        Sc = max(8, int(round(S / scale)))
        small = cv2.resize(tile_u8, (Sc, Sc), interpolation=cv2.INTER_AREA)
        feat = _local_normalise(_channels(small, self.conf.channels), np.ones((Sc, Sc), np.float32), self.sigma)
        R = self.R
        padded = np.pad(feat, ((0, 0), (R, R), (R, R)))
        # circular correlation is exact for camera cells [0, Sc) once N >= Sc + 2R (padded length)
        N = sfft.next_fast_len(Sc + 2 * R + 1, real=True)
        F = sfft.rfft2(padded, s=(N, N), workers=1)
        return TileFeatures(feat, padded, F, N, S / Sc, S)

    # --- templates --------------------------------------------------------------------------
    def slice_templates(self, slices_u8, hfov, vfov, pitch):
        """BEV templates of slices (n, S, S, 3) uint8 -> (n, C, 2R+1, 2R+1), mask (2R+1, 2R+1)."""
        import cv2

        S = slices_u8.shape[1]
        mx, my, mask = slice_bev_maps(self.R, self.conf.res_m, self.cam_h, S, hfov, vfov, pitch,
                                      self.conf.min_range_m)
        out = []
        # near the camera many slice pixels fall into one BEV cell: blur against aliasing
        sigma = max(0.5, 0.5 * S / 256.0)
        for s in slices_u8:
            s = cv2.GaussianBlur(s, (0, 0), sigma)
            bev = cv2.remap(s, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            out.append(_local_normalise(_channels(bev, self.conf.channels), mask, self.sigma))
        return np.stack(out), mask

    def pano_template(self, pano_u8):
        import cv2

        from slicecli.slicing import _pad

        H, W = pano_u8.shape[:2]
        mx, my, mask = pano_bev_maps(self.R, self.conf.res_m, self.cam_h, W, H, self.conf.min_range_m)
        bev = cv2.remap(np.ascontiguousarray(_pad(pano_u8)), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return _local_normalise(_channels(bev, self.conf.channels), mask, self.sigma)[None], mask

    def _rotated(self, tmpl, mask, az_deg):
        """Template (C, T, T) looking north, turned to look along ``az_deg`` (clockwise); made
        zero-mean and unit-norm under its rotated mask. Returns (T'' (C, T, T), n_mask)."""
        import cv2

        T = tmpl.shape[-1]
        c = (T - 1) / 2.0
        # cv2 angles are counter-clockwise in a y-up sense, i.e. clockwise on screen when negated
        M = cv2.getRotationMatrix2D((c, c), -az_deg, 1.0)
        m = cv2.warpAffine(mask, M, (T, T), flags=cv2.INTER_LINEAR) > 0.5
        out = np.empty_like(tmpl)
        for ch in range(tmpl.shape[0]):
            out[ch] = cv2.warpAffine(tmpl[ch], M, (T, T), flags=cv2.INTER_LINEAR)
        out *= m
        nm = int(m.sum())
        if nm == 0:
            return out, 0
        mean = out.sum(axis=(1, 2), keepdims=True) / nm
        out = (out - mean) * m
        norm = math.sqrt(float((out * out).sum())) + 1e-12
        return out / norm, nm

    # --- matching ---------------------------------------------------------------------------
    def _coarse(self, tf: TileFeatures, stack):
        """Batched FFT correlation. stack: (K, C, T, T). Returns scores (K, Sc, Sc)."""
        from scipy import fft as sfft

        K = stack.shape[0]
        N = tf.N
        Ft = sfft.rfft2(stack, s=(N, N), workers=1)
        corr = sfft.irfft2((tf.fft[None] * np.conj(Ft)).sum(axis=1), s=(N, N), workers=1)
        Sc = tf.feat.shape[-1]
        return corr[:, :Sc, :Sc]  # shift (dy, dx): template top-left at padded (dy, dx) = camera at tile cell (dy, dx)

    def _direct(self, tf: TileFeatures, tmpl, cy, cx, rad=1):
        """Scores of one template around camera cell (cy, cx): ((2rad+1)^2 array, offsets)."""
        T = tmpl.shape[-1]
        Sc = tf.feat.shape[-1]
        out = np.full((2 * rad + 1, 2 * rad + 1), -np.inf)
        for dy in range(-rad, rad + 1):
            for dx in range(-rad, rad + 1):
                y, x = cy + dy, cx + dx
                if 0 <= y < Sc and 0 <= x < Sc:
                    out[dy + rad, dx + rad] = float((tf.padded[:, y:y + T, x:x + T] * tmpl).sum())
        return out

    def match(self, tf: TileFeatures, tmpl, mask, az_offsets, prior_deg, window_deg):
        """Best camera pose for each template.

        tmpl: (K, C, T, T) BEV templates in their own frames; template ``k`` looks along
        ``heading + az_offsets[k]`` when the camera has ``heading``. Headings searched:
        ``prior +- window`` on the coarse grid, then refined.
        Returns dict of arrays (K,): ``x, y`` (tile px, camera), ``heading`` (deg), ``score``,
        and ``centroid (K, 2)`` the footprint centroid offset in tile px at that heading.
        """
        step = self.conf.heading_step_deg
        nh = max(1, int(math.floor(window_deg / step)))
        heads = prior_deg + step * np.arange(-nh, nh + 1)
        K = tmpl.shape[0]
        Sc = tf.feat.shape[-1]
        best = []
        scores = np.empty((K, len(heads), Sc, Sc), np.float32)
        nmask = np.ones((K, len(heads)))
        rot_cache = {}
        for k in range(K):
            stack = []
            for j, h in enumerate(heads):
                r, nm = self._rotated(tmpl[k], mask, h + az_offsets[k])
                rot_cache[(k, j)] = r
                stack.append(r)
                nmask[k, j] = max(nm, 1)
            scores[k] = self._coarse(tf, np.stack(stack)) / np.sqrt(nmask[k])[:, None, None]
        for k in range(K):
            j, cy, cx = np.unravel_index(np.argmax(scores[k]), scores[k].shape)
            h = heads[j]
            s_best = float(scores[k, j, cy, cx])
            dstep = step
            for _ in range(self.conf.refine_levels):
                dstep /= 2.0
                for h2 in (h - dstep, h + dstep):
                    r, nm = self._rotated(tmpl[k], mask, h2 + az_offsets[k])
                    loc = self._direct(tf, r, cy, cx) / math.sqrt(max(nm, 1))
                    iy, ix = np.unravel_index(np.argmax(loc), loc.shape)
                    if loc[iy, ix] > s_best:
                        s_best, h, cy, cx = float(loc[iy, ix]), h2, cy + iy - 1, cx + ix - 1
            r, nm = self._rotated(tmpl[k], mask, h + az_offsets[k])
            loc = self._direct(tf, r, cy, cx) / math.sqrt(max(nm, 1))
            sy, sx = _parabola(loc)
            # camera in matching cells -> tile px (cell centres at (i + 0.5) * scale - 0.5)
            x = (cx + sx + 0.5) * tf.scale - 0.5
            y = (cy + sy + 0.5) * tf.scale - 0.5
            best.append((x, y, h % 360.0, s_best, self._centroid(mask, h + az_offsets[k]) * tf.scale))
        return {"x": np.array([b[0] for b in best]), "y": np.array([b[1] for b in best]),
                "heading": np.array([b[2] for b in best]), "score": np.array([b[3] for b in best]),
                "centroid": np.array([b[4] for b in best])}

    def _centroid(self, mask, az_deg):
        """Footprint centroid offset from the camera (matching cells), turned to ``az_deg``."""
        T = mask.shape[-1]
        c = (T - 1) / 2.0
        ys, xs = np.nonzero(mask > 0.5)
        if len(xs) == 0:
            return np.zeros(2)
        dx, dy = xs.mean() - c, ys.mean() - c
        a = math.radians(az_deg)
        ca, sa = math.cos(a), math.sin(a)
        return np.array([ca * dx - sa * dy, sa * dx + ca * dy])


def _parabola(loc):
    """Sub-cell offset (dy, dx) of the peak at the centre of a 3x3 score patch."""
    def off(a, b, c):
        den = a - 2 * b + c
        if not np.isfinite(den) or den >= 0:
            return 0.0
        return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))

    return off(loc[0, 1], loc[1, 1], loc[2, 1]), off(loc[1, 0], loc[1, 1], loc[1, 2])
