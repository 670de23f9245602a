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
* coarse-to-fine: at twice ``res_m`` and in gray, every camera position and every heading of a
  grid ``heading_step`` apart is scored at once with batched FFTs; the best coarse candidates are
  refined at ``res_m`` in colour by direct evaluation (halved heading steps, +-1 cell), and a
  parabola through the peak gives sub-cell positions.

The slice's scene point is the centroid of its matched ground footprint: the camera estimate
plus the footprint centroid, rotated to the matched heading. The single-shot baseline uses the
same matcher on the whole 360-degree ground view (one disc-shaped template).

Units: tile px for positions, deg for angles, m for ``*_m`` settings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.estimators.base import Estimator, PairInput, SingleShot, SlicePoses


@dataclass(frozen=True)
class BevConf:
    """Settings of the bev matcher (units in the names)."""

    range_m: float = 20.0  # ground taken into the BEV, horizontal distance from the camera
    min_range_m: float = 1.0  # the camera's own footprint (car, pole) is left out
    res_m: float = 0.5  # fine matching resolution, m per BEV/tile cell (coarse: twice that)
    heading_step_deg: float = 15.0  # coarse heading grid
    refine_levels: int = 2  # heading step halvings around the coarse best
    norm_sigma_m: float = 3.0  # local normalisation window
    channels: str = "lab"  # "gray" or "lab" (luminance + 2 chroma)
    slice_size: int = 256  # the BEV at res_m needs no more; slices are cut at this size
    coarse_factor: float = 2.0  # coarse level resolution = coarse_factor * res_m
    coarse_channels: str = "lab"
    candidates: int = 1  # coarse candidates refined at the fine level

    @classmethod
    def from_dict(cls, d):
        from slicecli.config import check_keys

        conf = cls(**check_keys(cls, d, "bev"))
        for key in ("channels", "coarse_channels"):
            if getattr(conf, key) not in ("gray", "lab"):
                raise SlicecliError(f"bev: {key} must be 'gray' or 'lab', got {getattr(conf, key)!r}")
        return conf


# --------------------------------------------------------------------------------------------
# images -> feature channels
def match_channels(img_u8, mode):
    """(H, W, 3) uint8 BGR -> (C, H, W) float32 (C = 1 or 3)."""
    import cv2

    if mode == "gray":
        return cv2.cvtColor(img_u8, cv2.COLOR_BGR2GRAY).astype(np.float32)[None] / 255.0
    lab = cv2.cvtColor(img_u8, cv2.COLOR_BGR2LAB).astype(np.float32) / 255.0
    return np.ascontiguousarray(lab.transpose(2, 0, 1))


def local_normalise(x, mask, sigma_px):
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


class LabFeatures:
    """bev's hand-made matching features: Lab (or gray) channels, locally normalised in a
    Gaussian window of ``norm_sigma_m``. :class:`BevMatcher` asks a features object for

    * ``tile(img_u8 (S', S', 3), res_m, mode) -> (C, S', S')`` (the tile resized to a level), and
    * ``template(bev_u8 (T, T, 3), mask (T, T), res_m, mode) -> (C, T, T)`` (a BEV, 0 outside
      ``mask``);

    a learned model brings its own (``--estimator bev-net``: :mod:`slicecli.learned.bevnet`)."""

    def __init__(self, norm_sigma_m: float):
        self.norm_sigma_m = float(norm_sigma_m)

    def tile(self, img_u8, res_m, mode):
        S = img_u8.shape[0]
        return local_normalise(match_channels(img_u8, mode), np.ones((S, S), np.float32), self.norm_sigma_m / res_m)

    def template(self, bev_u8, mask, res_m, mode):
        return local_normalise(match_channels(bev_u8, mode), mask, self.norm_sigma_m / res_m)

    @staticmethod
    def spectra(conj_fft):
        """The templates' conjugate spectra (M, C, N, N//2 + 1) complex64, in the layout
        :meth:`contract` takes (numpy: as they are); computed once per query."""
        return conj_fft

    @staticmethod
    def contract(tile_fft, spectra):
        """The channel sum of the cross-power spectra: tile (C, N, N//2 + 1), the templates'
        :meth:`spectra` -> (M, N, N//2 + 1). Elementwise, channel by channel in order: each
        template's numbers do not depend on how many are contracted at once."""
        return (tile_fft[None] * spectra).sum(axis=1)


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


def antialiased(slices_u8):
    """Slices (n, S, S, 3) blurred before their BEV projection: near the camera many slice
    pixels fall into one BEV cell (sigma 0.5 px per 256 px of slice side)."""
    import cv2

    sigma = max(0.5, 0.5 * slices_u8.shape[1] / 256.0)
    return [cv2.GaussianBlur(s, (0, 0), sigma) for s in slices_u8]


def project_bev(images, maps, pad: bool):
    """Images -> their BEVs by the remap tables ``maps = (map_x, map_y, mask)`` of
    :func:`slice_bev_maps` / :func:`pano_bev_maps` (``pad``: panoramas, one wrapped column each
    side). Returns ``(list of (T, T, 3) uint8, mask (T, T))``."""
    import cv2

    from slicecli.slicing import pad_wrapped

    mx, my, mask = maps
    out = []
    for img in images:
        src = np.ascontiguousarray(pad_wrapped(img)) if pad else img
        out.append(cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
    return out, mask


# --------------------------------------------------------------------------------------------
@dataclass
class Level:
    """One resolution of the pyramid: locally normalised tile features (zero border of R)."""

    feat: np.ndarray  # (C, Sc, Sc)
    padded: np.ndarray  # (C, Sc + 2R, Sc + 2R)
    R: int  # template radius, cells
    res_m: float
    scale: float  # tile px per cell
    fft: np.ndarray | None = None  # rfft2 of padded at (N, N), coarse level only
    N: int = 0


@dataclass
class TileFeatures:
    coarse: Level
    fine: Level
    size: int  # tile size, px


@dataclass
class Templates:
    """BEV templates of one view at both levels, looking north: (K, C, T, T) and masks (T, T)."""

    coarse: np.ndarray
    coarse_mask: np.ndarray
    fine: np.ndarray
    fine_mask: np.ndarray


def grid_cells(S: int, mpp: float, res_m: float) -> int:
    """Cells per side of an ``S``-px tile (``mpp`` m/px) at ``res_m`` m per cell: a level's size
    (bev-net's training grid is the same)."""
    return max(8, int(round(S / (res_m / mpp))))


class BevMatcher:
    """Matches BEV templates against a tile. One instance per (conf, tile m/px, camera height).

    Two levels: a coarse one (gray, ``2 * res_m``) searched exhaustively over positions and the
    heading grid with batched FFTs, and a fine one (``channels``, ``res_m``) that refines the best
    coarse candidates by direct evaluation.
    """

    def __init__(self, conf: BevConf, meters_per_pixel: float, cam_height_m: float, features=None):
        self.conf = conf
        self.features = features if features is not None else LabFeatures(conf.norm_sigma_m)
        self.mpp = float(meters_per_pixel)
        self.cam_h = float(cam_height_m)
        self.res_f = conf.res_m
        self.res_c = conf.res_m * conf.coarse_factor
        self.R_f = int(math.ceil(conf.range_m / self.res_f))
        self.R_c = int(math.ceil(conf.range_m / self.res_c))
        self._one_level = (self.res_c, self.R_c, conf.coarse_channels) == (self.res_f, self.R_f, conf.channels)

    # --- tile ------------------------------------------------------------------------------
    def _level(self, tile_u8, res_m, R, mode, with_fft):
        import cv2
        from scipy import fft as sfft

        S = tile_u8.shape[0]
        Sc = grid_cells(S, self.mpp, res_m)
        small = cv2.resize(tile_u8, (Sc, Sc), interpolation=cv2.INTER_AREA)
        feat = self.features.tile(small, res_m, mode)
        padded = np.pad(feat, ((0, 0), (R, R), (R, R)))
        lev = Level(feat, padded, R, res_m, S / Sc)
        if with_fft:
            # circular correlation is exact for camera cells [0, Sc) once N >= Sc + 2R
            lev.N = sfft.next_fast_len(Sc + 2 * R + 1, real=True)
            lev.fft = sfft.rfft2(padded, s=(lev.N, lev.N), workers=1)
        return lev

    def tile_features(self, tile_u8) -> TileFeatures:
        S = tile_u8.shape[0]
        if tile_u8.ndim != 3 or tile_u8.shape[1] != S or tile_u8.shape[2] != 3:
            raise ValueError(f"tile must be a square (S, S, 3) image, got {tile_u8.shape}")
        coarse = self._level(tile_u8, self.res_c, self.R_c, self.conf.coarse_channels, True)
        # one level searched and refined (bev-net: coarse_factor 1, one feature mode): the same
        # numbers, computed once
        fine = coarse if self._one_level else self._level(tile_u8, self.res_f, self.R_f, self.conf.channels, False)
        return TileFeatures(coarse, fine, S)

    # --- templates --------------------------------------------------------------------------
    def _bevs(self, images, maps_for, pad):
        out = {}
        for lvl, res, R, mode in (("coarse", self.res_c, self.R_c, self.conf.coarse_channels),
                                  ("fine", self.res_f, self.R_f, self.conf.channels)):
            if lvl == "fine" and self._one_level:
                out["fine"] = out["coarse"]
                continue
            bevs, mask = project_bev(images, maps_for(R, res), pad)
            out[lvl] = (np.stack([self.features.template(b, mask, res, mode) for b in bevs]), mask)
        return Templates(out["coarse"][0], out["coarse"][1], out["fine"][0], out["fine"][1])

    def slice_templates(self, slices_u8, hfov, vfov, pitch) -> Templates:
        """BEV templates of slices (n, S, S, 3) uint8 (each looking north in its own frame)."""
        S = slices_u8.shape[1]
        return self._bevs(antialiased(slices_u8), lambda R, res: slice_bev_maps(R, res, self.cam_h, S, hfov, vfov,
                                                                                 pitch, self.conf.min_range_m), pad=False)

    def pano_template(self, pano_u8) -> Templates:
        """The 360-degree ground BEV of a panorama (its centre column = local north)."""
        H, W = pano_u8.shape[:2]
        return self._bevs([pano_u8], lambda R, res: pano_bev_maps(R, res, self.cam_h, W, H, self.conf.min_range_m),
                          pad=True)

    @staticmethod
    def rotated(tmpl, mask, az_deg):
        """Template (C, T, T) looking north, turned to look along ``az_deg`` (clockwise); made
        zero-mean and unit-norm under its rotated mask. Returns (T'' (C, T, T), n_mask)."""
        import cv2

        T = tmpl.shape[-1]
        c = (T - 1) / 2.0
        # cv2's positive angles turn counter-clockwise on screen: negate for clockwise
        M = cv2.getRotationMatrix2D((c, c), -az_deg, 1.0)
        m = cv2.warpAffine(mask, M, (T, T), flags=cv2.INTER_LINEAR) > 0.5
        src = np.ascontiguousarray(tmpl.transpose(1, 2, 0)) if tmpl.shape[0] > 1 else tmpl[0]
        rot = cv2.warpAffine(src, M, (T, T), flags=cv2.INTER_LINEAR)
        out = (rot.transpose(2, 0, 1) if rot.ndim == 3 else rot[None]) * m
        nm = int(m.sum())
        if nm == 0:
            return out, 0
        out = (out - out.sum(axis=(1, 2), keepdims=True) / nm) * m
        return out / (math.sqrt(float((out * out).sum())) + 1e-12), nm

    # --- matching ---------------------------------------------------------------------------
    @staticmethod
    def _direct(lev: Level, tmpl, nm, cy, cx, rad):
        """Scores of one template for camera cells within ``rad`` of (cy, cx): (2rad+1, 2rad+1),
        -inf outside the tile."""
        T = tmpl.shape[-1]
        Sc = lev.feat.shape[-1]
        out = np.full((2 * rad + 1, 2 * rad + 1), -np.inf)
        norm = math.sqrt(max(nm, 1))
        P = lev.padded
        for y in range(max(0, cy - rad), min(Sc - 1, cy + rad) + 1):
            for x in range(max(0, cx - rad), min(Sc - 1, cx + rad) + 1):
                out[y - cy + rad, x - cx + rad] = float((P[:, y:y + T, x:x + T] * tmpl).sum()) / norm
        return out

    def search(self, tm: Templates, az_offsets, prior_deg, window_deg) -> "QuerySearch":
        """The query's side of :meth:`match` for templates ``tm`` (done once for all its tiles)."""
        return QuerySearch(self, tm, az_offsets, prior_deg, window_deg)

    def match(self, tf: TileFeatures, tm: Templates, az_offsets, prior_deg, window_deg, logit_scale=None):
        """Best camera pose for each template of ``tm``.

        Template ``k`` looks along ``heading + az_offsets[k]`` when the camera has ``heading``;
        headings searched: ``prior +- window`` (coarse grid, then halved steps).
        Returns dict of arrays (K,): ``x, y`` (tile px, camera), ``heading`` (deg), ``score``
        (fine-level NCC), and ``centroid (K, 2)``: footprint centroid offset in tile px; with
        ``logit_scale`` also ``lse (K,)``, the log-sum-exp of ``logit_scale`` x the coarse scores
        over every heading of the grid and every camera cell (a learned model's match evidence),
        and ``peak (K,)``, the largest of those scaled scores minus ``lse`` (the log of the best
        cell's share of the softmax, <= 0: how concentrated the evidence is).
        One pair; :meth:`match_search` with a kept :meth:`search` is the same for many tiles.
        """
        return self.match_search(tf, self.search(tm, az_offsets, prior_deg, window_deg), logit_scale)

    def match_search(self, tf: TileFeatures, qs: "QuerySearch", logit_scale=None):
        """:meth:`match` of one tile against a query's prepared :class:`QuerySearch`: the tile's
        work only (the channel contraction of the spectra of every template and heading at
        once, one batched inverse FFT, then each template's refinement)."""
        from scipy import fft as sfft

        c, f = tf.coarse, tf.fine
        N, Sc = c.N, c.feat.shape[-1]
        K, H = qs.nmask.shape
        corr = sfft.irfft2(self.features.contract(c.fft, qs.spectra(N)), s=(N, N), workers=1)
        # output cell (y, x) = template top-left at padded (y, x) = camera at tile cell (y, x)
        scores = (corr[:, :Sc, :Sc] / np.sqrt(np.maximum(qs.nmask, 1)).reshape(-1)[:, None, None]).reshape(K, H, Sc, Sc)
        step = self.conf.heading_step_deg
        ratio = c.scale / f.scale  # fine cells per coarse cell
        out = {k: [] for k in ("x", "y", "heading", "score", "centroid") + (("lse", "peak") if logit_scale else ())}
        for k in range(K):
            sc = scores[k]
            if logit_scale:
                z = float(logit_scale) * sc
                lse = float(z.max() + np.log(np.exp(z - z.max()).sum()))
                out["lse"].append(lse)
                out["peak"].append(float(z.max()) - lse)
            flat = sc.reshape(H, -1)
            per_h = flat.argmax(axis=1)
            order = np.argsort(-flat[np.arange(H), per_h])[: self.conf.candidates]
            best = (-np.inf, 0.0, 0, 0)
            for j in order:
                cy, cx = np.unravel_index(per_h[j], sc.shape[1:])
                fy = int(round((cy + 0.5) * ratio - 0.5))
                fx = int(round((cx + 0.5) * ratio - 0.5))
                cand = self._refine(f, qs, k, qs.heads[j], fy, fx, step, int(math.ceil(ratio)))
                if cand[0] > best[0]:
                    best = cand
            s_best, h, fy, fx = best
            r, nm = qs.fine(k, h)
            sy, sx = _parabola(self._direct(f, r, nm, fy, fx, 1))
            out["x"].append((fx + sx + 0.5) * f.scale - 0.5)
            out["y"].append((fy + sy + 0.5) * f.scale - 0.5)
            out["heading"].append(h % 360.0)
            out["score"].append(s_best)
            out["centroid"].append(self.centroid(qs.tm.fine_mask, h + qs.offs[k]) * f.scale)
        return {k: np.array(v) for k, v in out.items()}

    def _refine(self, f, qs, k, h, fy, fx, step, rad):
        r, nm = qs.fine(k, h)
        loc = self._direct(f, r, nm, fy, fx, rad)
        iy, ix = np.unravel_index(np.argmax(loc), loc.shape)
        s_best, fy, fx = float(loc[iy, ix]), fy + iy - rad, fx + ix - rad
        dstep = step
        for _ in range(self.conf.refine_levels):
            dstep /= 2.0
            h0 = h
            for h2 in (h0 - dstep, h0 + dstep):
                r, nm = qs.fine(k, h2)
                loc = self._direct(f, r, nm, fy, fx, 1)
                iy, ix = np.unravel_index(np.argmax(loc), loc.shape)
                if loc[iy, ix] > s_best:
                    s_best, h, fy, fx = float(loc[iy, ix]), h2, fy + iy - 1, fx + ix - 1
        return s_best, h, fy, fx

    @staticmethod
    def centroid(mask, az_deg):
        """Footprint centroid offset from the camera (cells), turned to ``az_deg``."""
        T = mask.shape[-1]
        c = (T - 1) / 2.0
        ys, xs = np.nonzero(mask > 0.5)
        if len(xs) == 0:
            return np.zeros(2)
        dx, dy = xs.mean() - c, ys.mean() - c
        a = math.radians(az_deg)
        ca, sa = math.cos(a), math.sin(a)
        return np.array([ca * dx - sa * dy, sa * dx + ca * dy])


class QuerySearch:
    """A query's side of :meth:`BevMatcher.match`, shared by all its candidate tiles: every
    template turned to every heading of the coarse grid (zero-mean, unit-norm: ``stack (K, H, C,
    T, T)``, ``nmask (K, H)``), their conjugate spectra per FFT size ``N`` (one per tile size)
    in the features' contraction layout, and the fine templates turned to each heading the
    refinements ask for (memoised: the halvings around the grid give the same few angles for
    every tile). The numbers are those :meth:`BevMatcher.match` computes pair by pair.
    """

    def __init__(self, matcher: BevMatcher, tm: Templates, az_offsets, prior_deg, window_deg):
        step = matcher.conf.heading_step_deg
        nh = max(1, int(math.floor(window_deg / step)))
        self.heads = prior_deg + step * np.arange(-nh, nh + 1)
        self.tm, self.offs, self.features = tm, np.asarray(az_offsets, dtype=np.float64), matcher.features
        K = tm.coarse.shape[0]
        rots = [[matcher.rotated(tm.coarse[k], tm.coarse_mask, h + self.offs[k]) for h in self.heads] for k in range(K)]
        self.stack = np.stack([np.stack([r[0] for r in rk]) for rk in rots])
        self.nmask = np.array([[r[1] for r in rk] for rk in rots])
        from slicecli.cache import LRU

        # per FFT size: one per tile size, a few on DReSS-D (its tiles' own m/px); ~40 MB each
        self._spectra, self._fine = LRU(3), {}

    def spectra(self, N: int):
        """The conjugate rfft2 at (N, N) of every turned coarse template, (K * H, ...) in the
        features' layout (:meth:`LabFeatures.spectra`)."""
        from scipy import fft as sfft

        K, H = self.nmask.shape
        flat = self.stack.reshape((K * H,) + self.stack.shape[2:])
        return self._spectra.get(N, lambda: self.features.spectra(np.conj(sfft.rfft2(flat, s=(N, N), workers=1))))

    def fine(self, k: int, az_deg: float):
        """Fine template ``k`` for the camera heading ``az_deg``: (T'' (C, T, T), n_mask)."""
        key = (k, az_deg)
        if key not in self._fine:
            r, nm = BevMatcher.rotated(self.tm.fine[k], self.tm.fine_mask, az_deg + self.offs[k])
            # C order: the refinement multiplies it with ~80 feature windows per tile, and a
            # channel-last layout makes every product a strided gather (~25 % of _direct's time);
            # the products, formed in the feature windows' C order either way, are the same
            self._fine[key] = (np.ascontiguousarray(r), nm)
        return self._fine[key]


def _parabola(loc):
    """Sub-cell offset (dy, dx) of the peak at the centre of a 3x3 score patch."""
    def off(a, b, c):
        den = a - 2 * b + c
        if not np.isfinite(den) or den >= 0:
            return 0.0
        return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))

    return off(loc[0, 1], loc[1, 1], loc[2, 1]), off(loc[1, 0], loc[1, 1], loc[1, 2])


class QueryViews:
    """A query's two searches, kept between its pairs: the slices' (:class:`QuerySearch` of its
    ``n`` BEV templates) and, built on first use, the whole panorama's (the single shot)."""

    def __init__(self, matcher: BevMatcher, item: PairInput, slice_size: int):
        from dataclasses import replace

        from slicecli.slicing import make_slices

        sc = replace(item.slicing, size=slice_size)
        self.n, self.item = sc.n, item
        tm = matcher.slice_templates(make_slices(item.pano, sc), sc.hfov, sc.vfov, sc.pitch)
        self.slices = matcher.search(tm, 360.0 * np.arange(sc.n) / sc.n, item.prior_heading, item.window_deg)
        self._pano = None

    def pano(self, matcher: BevMatcher) -> QuerySearch:
        if self._pano is None:
            it = self.item
            self._pano = matcher.search(matcher.pano_template(it.pano), np.zeros(1), it.prior_heading, it.window_deg)
        return self._pano


class BevEstimator(Estimator):
    """The ``bev`` estimator: one :class:`BevMatcher` per (metres per pixel, camera height).

    Pairs are grouped by query (:meth:`run_many`): a query's slices, templates and their spectra
    at every searched heading (:class:`QueryViews`) are made once for all its candidate tiles, a
    tile's features and spectrum once for every query that has it; both are kept in bounded
    caches (:class:`~slicecli.cache.LRU`, keyed by the images' bytes) between the
    chunks a worker gets. The numbers are those of the pair-by-pair search: a cached entry is
    what the pair would have computed.
    """

    name = "bev"
    needs_images = True
    groups_by_query = True
    #: tiles whose features a worker keeps (~1-2 MB each on a 70-m tile) and queries whose
    #: searches it keeps (~15-40 MB each: 13 views x 7 headings of spectra); the stage hands a
    #: worker whole queries, so one would do
    TILE_CACHE = 64
    QUERY_CACHE = 2

    def __init__(self, conf=None):
        self.init_search(conf if isinstance(conf, BevConf) else BevConf.from_dict(conf))

    def init_search(self, conf: BevConf, features=None, logit_scale=None):
        """The matchers, caches and search settings (``features``: :class:`LabFeatures` by
        default; ``logit_scale``: a learned model's, for the ``lse`` of :meth:`BevMatcher.match`)."""
        from slicecli.cache import LRU

        self.conf, self.features, self.logit_scale = conf, features, logit_scale
        self._matchers = {}
        self.tiles, self.queries = LRU(self.TILE_CACHE), LRU(self.QUERY_CACHE)

    def _matcher(self, item):
        key = (item.meters_per_pixel, item.cam_height_m)
        if key not in self._matchers:
            self._matchers[key] = BevMatcher(self.conf, *key, features=self.features)
        return self._matchers[key]

    def run(self, item: PairInput, single_shot: bool = True):
        return self.run_many([item], single_shot)[0]

    def run_many(self, items, single_shot: bool = True):
        """list of PairInput -> list of (SlicePoses, SingleShot or None), in order; the pairs
        of one query (same panorama bytes, slicing, camera height and heading prior) share its
        :class:`QueryViews`."""
        from slicecli.cache import digest

        groups = {}
        for i, it in enumerate(items):
            if it.pano is None or it.tile is None:
                raise SlicecliError(f"the {self.name} estimator needs the panorama and the tile", query=it.query_id)
            key = (digest(it.pano), it.slicing, it.cam_height_m, it.prior_heading, it.window_deg)
            groups.setdefault(key, []).append(i)
        out = [None] * len(items)
        for key, idx in groups.items():
            first = items[idx[0]]
            q = self.queries.get(key, lambda it=first: QueryViews(self._matcher(it), it, self.conf.slice_size))
            for i in idx:
                out[i] = self._pair(items[i], q, single_shot)
        return out

    def _pair(self, item, q: QueryViews, single_shot):
        from slicecli.cache import digest

        m = self._matcher(item)
        tf = self.tiles.get((item.meters_per_pixel, digest(item.tile)), lambda: m.tile_features(item.tile))
        poses = self.poses(item, m.match_search(tf, q.slices, self.logit_scale))
        ss = None
        if single_shot:
            s = m.match_search(tf, q.pano(m))
            ss = SingleShot(float(s["x"][0]), float(s["y"][0]), float(s["heading"][0]), float(s["score"][0]))
        return poses, ss

    def poses(self, item: PairInput, r: dict) -> SlicePoses:
        """The slices' poses from :meth:`BevMatcher.match`'s arrays: scene point = camera +
        footprint centroid."""
        cam = np.stack([r["x"], r["y"]], axis=1)
        return SlicePoses(cam + r["centroid"], r["heading"], r["score"], {"camera": cam})
