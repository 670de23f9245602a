"""Slicing (SPEC section 2): equirectangular panorama -> n perspective slices, per-slice scene
position ground truth from depth, the per-slice reference rotation and its restoration.

Geometry. Slice ``i`` of a panorama with heading ``psi`` looks along azimuth ``psi + 360 i/n``,
pitched ``pitch`` degrees below the horizon; it is a pinhole image of ``size x size`` px with
HFoV/VFoV in degrees. A slice pixel ``(c, r)`` (integer = pixel centre, as OpenCV) has the camera
ray ``(c - (S-1)/2) / f_x`` right, ``(r - (S-1)/2) / f_y`` down, 1 forward, before the pitch.
Panorama column ``u`` looks at azimuth ``psi + 360 (u - W/2) / W`` and row ``v`` at elevation
``90 - 180 (v + 0.5) / H`` (SPEC section 1).

The remap tables depend only on the geometry, so they are computed once per
``(W, H, n, hfov, vfov, pitch, size)`` and cached; slices differ by a horizontal shift of
``W / n`` panorama columns, applied to one shared table.

Two conventions (``SliceConf.convention``, presets in :data:`PRESETS`):

* ``project`` (``default`` preset): slice ``i`` looks along ``psi + 360 i / n`` (slice 0 along
  the heading), the geometry above.
* ``slice-loc``: the public Slice-Loc preprocessing (SPEC 5.6). Slice ``i`` is centred on the
  panorama direction ``theta_i = 360 i / n + rotation`` measured clockwise from column 0 (which
  faces ``psi - 180`` in a north-centred panorama, so slice ``i`` looks along
  ``psi + 180 + theta_i``). Pixel ``(r, c)`` of an ``S x S`` slice with half-width
  ``t = tan(fov / 2)`` is the ray ``(a, b, -1)``, ``a = (r + 1/2) 2t/S - t`` (down),
  ``b = (c + 1/2) 2t/S - t`` (right), turned by ``theta`` about the down axis and then by
  ``-pitch`` about the turned right axis; a unit ray ``v`` samples the panorama at row
  ``(asin v_0 + 90 deg) / 180 deg * H`` and column ``(atan2(v_1, -v_2) mod 360 deg) / 360 deg * W``
  (cv2 pixel-centre coordinates, bilinear, wrapped at the borders).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from slicecli.cache import LRU, digest
from slicecli.errors import SlicecliError


@dataclass(frozen=True)
class SliceConf:
    """n slices; hfov, vfov, pitch in deg (pitch > 0 looks down); size in px; window_m: scene
    points farther than this (horizontal distance, m) from the camera are left out of the
    scene-position ground truth (the public reference uses 20 m; None = no window)."""

    n: int = 12
    hfov: float = 90.0
    vfov: float = 90.0
    pitch: float = 30.0
    size: int = 512
    window_m: float | None = 20.0
    convention: str = "project"  # project | slice-loc (see the module doc)

    def __post_init__(self):
        if self.convention not in CONVENTIONS:
            raise SlicecliError(f"slicing: convention must be one of {', '.join(CONVENTIONS)}, got {self.convention!r}")
        if self.convention == "slice-loc" and self.hfov != self.vfov:
            raise SlicecliError("slicing: the slice-loc convention has one FoV (hfov = vfov)")
        if self.n < 3:
            raise SlicecliError(f"slicing: n must be >= 3 (OSA-CVL needs 3 slices), got {self.n}")
        if not (0 < self.hfov < 180 and 0 < self.vfov < 180):
            raise SlicecliError(f"slicing: FoVs must be in (0, 180) deg, got {self.hfov}, {self.vfov}")
        if self.size < 8:
            raise SlicecliError(f"slicing: size must be >= 8 px, got {self.size}")

    @classmethod
    def from_dict(cls, d: dict | None) -> "SliceConf":
        from slicecli.config import check_keys

        return cls(**check_keys(cls, d, "slicing"))


CONVENTIONS = ("project", "slice-loc")
# named slicings: this project's default, and the public Slice-Loc preprocessing
# (crop_panorama_image: n = 12, FoV 90, 30 deg down, 512 x 512, slice 0 on column 0)
PRESETS = {"default": SliceConf(), "slice-loc": SliceConf(convention="slice-loc")}


def slice_azimuths(n: int, psi: float = 0.0, convention: str = "project", rotation: float = 0.0) -> np.ndarray:
    """(n,) central azimuth of every slice, deg in [0, 360), for a panorama of heading ``psi``
    (its centre column's azimuth); ``rotation`` only in the slice-loc convention."""
    if convention == "slice-loc":
        return np.mod(psi + 180.0 + rotation + 360.0 * np.arange(n) / n, 360.0)
    return np.mod(psi + 360.0 * np.arange(n) / n, 360.0)


@lru_cache(maxsize=64)
def sliceloc_rays(size: int, fov: float, pitch: float, theta: float):
    """Unit rays ``(3, S, S)`` float64 of a slice-loc slice (module doc): components (down,
    right-at-column-0, backward-at-column-0) in the panorama's frame."""
    t = math.tan(math.radians(fov) / 2.0)
    g = (np.arange(size) + 0.5) * (2.0 * t / size) - t
    ray = np.stack([np.broadcast_to(g[:, None], (size, size)), np.broadcast_to(g[None, :], (size, size)),
                    -np.ones((size, size))])
    th, al = math.radians(theta), -math.radians(pitch)
    turn = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(th), -math.sin(th)], [0.0, math.sin(th), math.cos(th)]])
    k = np.array([0.0, math.cos(th), math.sin(th)])  # the turned right axis
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    tilt = math.cos(al) * np.eye(3) + math.sin(al) * kx + (1.0 - math.cos(al)) * np.outer(k, k)  # Rodrigues
    v = np.tensordot(tilt @ turn, ray, axes=1)
    v /= np.linalg.norm(v, axis=0)
    v.setflags(write=False)
    return v


@lru_cache(maxsize=256)
def sliceloc_maps(W: int, H: int, size: int, fov: float, pitch: float, theta: float):
    """cv2.remap tables ``(map_col, map_row)`` (S, S) float32 of a slice-loc slice centred on
    ``theta`` deg clockwise from the panorama's column 0 (unpadded panorama, BORDER_WRAP)."""
    v = sliceloc_rays(size, fov, pitch, theta)
    row = (np.arcsin(np.clip(v[0], -1.0, 1.0)) + math.pi / 2.0) / math.pi * H
    col = np.mod(np.arctan2(v[1], -v[2]), 2.0 * math.pi) / (2.0 * math.pi) * W
    return col.astype(np.float32), row.astype(np.float32)


def _sliceloc_slices(pano, conf: SliceConf, rotation: float, interpolation):
    import cv2

    H, W = pano.shape[:2]
    out = [cv2.remap(pano, *sliceloc_maps(W, H, conf.size, conf.hfov, conf.pitch, 360.0 * i / conf.n + rotation),
                     interpolation, borderMode=cv2.BORDER_WRAP) for i in range(conf.n)]
    return np.stack(out)


@lru_cache(maxsize=32)
def slice_rays(size: int, hfov: float, vfov: float, pitch: float):
    """Per slice pixel: azimuth relative to the slice's central azimuth and elevation (deg).

    Returns ``(rel_az (S, S), elev (S, S))`` float64, read-only.
    """
    fx = (size / 2.0) / math.tan(math.radians(hfov) / 2.0)
    fy = (size / 2.0) / math.tan(math.radians(vfov) / 2.0)
    c = (np.arange(size) - (size - 1) / 2.0)
    xr = np.broadcast_to(c[None, :] / fx, (size, size))  # right
    yd = np.broadcast_to(c[:, None] / fy, (size, size))  # down
    p = math.radians(pitch)
    # camera frame (right, up, forward) = (xr, -yd, 1), pitched down by p about the right axis
    up = -yd * math.cos(p) - math.sin(p)
    fwd = math.cos(p) - yd * math.sin(p)
    rel_az = np.degrees(np.arctan2(xr, fwd))
    elev = np.degrees(np.arctan2(up, np.hypot(xr, fwd)))
    rel_az.setflags(write=False)
    elev.setflags(write=False)
    return rel_az, elev


@lru_cache(maxsize=32)
def _base_map(W: int, H: int, size: int, hfov: float, vfov: float, pitch: float):
    rel_az, elev = slice_rays(size, hfov, vfov, pitch)
    mx = (W / 2.0 + W * rel_az / 360.0).astype(np.float32)  # slice 0, before the shift
    my = ((90.0 - elev) * H / 180.0 - 0.5).astype(np.float32)
    return mx, my


@lru_cache(maxsize=256)
def slice_maps(W: int, H: int, conf: SliceConf, i: int):
    """cv2.remap tables ``(map_x, map_y)`` (S, S) float32 of slice ``i`` into a ``W x H``
    panorama padded with one wrapped column on each side (see :func:`pad_wrapped`)."""
    mx, my = _base_map(W, H, conf.size, conf.hfov, conf.vfov, conf.pitch)
    shift = W * i / conf.n
    # +1: the padded panorama starts with a copy of the last column
    return (np.mod(mx + shift, W) + 1.0).astype(np.float32), my


@lru_cache(maxsize=16)
def _all_maps_fixed(W: int, H: int, conf: SliceConf):
    """All n slices' tables stacked to (n*S, S), in OpenCV's fixed-point form: one remap call
    for the whole panorama, ~2x faster than float tables (1/32-px interpolation steps)."""
    import cv2

    mx = np.concatenate([slice_maps(W, H, conf, i)[0] for i in range(conf.n)])
    my = np.concatenate([slice_maps(W, H, conf, i)[1] for i in range(conf.n)])
    return cv2.convertMaps(mx, my, cv2.CV_16SC2)


def pad_wrapped(img):
    """(H, W[, C]) panorama -> (H, W + 2[, C]) with one wrapped column on each side, so that
    interpolating remap tables read across the azimuth seam (0 = 360 deg)."""
    return np.concatenate([img[:, -1:], img, img[:, :1]], axis=1)


def make_slices(pano, conf: SliceConf, interpolation=None, rotation: float = 0.0):
    """Cut a panorama into ``conf.n`` perspective slices.

    pano: (H, W[, C]) array (any dtype cv2.remap takes). Returns (n, S, S[, C]) array, slice ``i``
    looking along ``slice_azimuths(n, psi, conf.convention, rotation)[i]`` (``psi`` = the
    panorama's heading): ``psi + 360 i / n`` in the project convention. Bilinear by default;
    rows above/below the panorama repeat its border (project) or wrap (slice-loc, as the public
    code). ``rotation`` (deg) is the slice-loc preprocessing's offset; the project convention
    takes orientation noise as a rolled panorama instead (:func:`roll_panorama`).
    """
    import cv2

    interpolation = cv2.INTER_LINEAR if interpolation is None else interpolation
    if conf.convention == "slice-loc":
        return _sliceloc_slices(pano, conf, rotation, interpolation)
    if rotation:
        raise SlicecliError("slicing: rotation is a slice-loc convention setting; roll the panorama instead")
    H, W = pano.shape[:2]
    padded = np.ascontiguousarray(pad_wrapped(pano))
    out = cv2.remap(padded, *_all_maps_fixed(W, H, conf), interpolation, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape((conf.n, conf.size, conf.size) + pano.shape[2:])


def roll_panorama(pano, rot_deg: float):
    """Simulate an orientation prior error as CCVPE does: roll by ``round(rot/360 W)`` columns.

    Returns ``(rolled, heading)``: the centre column of ``rolled`` faces azimuth ``heading`` (deg
    in [0, 360), exact for the integer shift) if ``pano`` was north-aligned.
    """
    W = pano.shape[1]
    k = int(round(rot_deg / 360.0 * W))
    return np.roll(pano, -k, axis=1), (360.0 * k / W) % 360.0


def _slice_samples(W: int, H: int, conf: SliceConf, i: int, psi: float, rotation: float):
    """Where slice ``i`` samples the panorama and what it sees: ``(maps, border, az (S, S),
    elev (S, S))``; maps for cv2.remap of the padded (project) or unpadded (slice-loc) panorama,
    absolute azimuth and elevation of every slice pixel (deg)."""
    import cv2

    if conf.convention == "slice-loc":
        theta = 360.0 * i / conf.n + rotation
        v = sliceloc_rays(conf.size, conf.hfov, conf.pitch, theta)
        az = psi - 180.0 + np.degrees(np.arctan2(v[1], -v[2]))
        elev = -np.degrees(np.arcsin(np.clip(v[0], -1.0, 1.0)))
        return sliceloc_maps(W, H, conf.size, conf.hfov, conf.pitch, theta), cv2.BORDER_WRAP, az, elev
    rel_az, elev = slice_rays(conf.size, conf.hfov, conf.vfov, conf.pitch)
    return slice_maps(W, H, conf, i), cv2.BORDER_REPLICATE, slice_azimuths(conf.n, psi)[i] + rel_az, elev


#: the last queries' :func:`scene_offsets`, by the depth's bytes and the settings: a query's
#: truth is the same for all its candidate tiles (only the camera pixel differs), and its
#: remaps cost ~80 ms at 1024 x 512 (a bev-net pair's search is ~30 ms)
scene_offsets_cache = LRU(8)


def scene_offsets(depth, conf: SliceConf, psi: float = 0.0, rotation: float = 0.0):
    """Per-slice mean ground offset of the scene (paper eqs. 1-4), metres from the camera.

    depth: (H, W) range along each viewing ray (m), 0 / non-finite = invalid (sky); psi: the
    panorama's heading (deg). Every slice pixel with valid depth is back-projected and laid on
    the ground plane; points farther than ``conf.window_m`` (horizontal) are dropped.
    Returns ``(east_north (n, 2) m, NaN where no pixel is valid; valid_count (n,) int)``,
    fresh arrays, computed once per depth and settings while they are in
    :data:`scene_offsets_cache`.
    """
    key = (digest(np.asarray(depth)), conf, float(psi), float(rotation))
    en, count = scene_offsets_cache.get(key, lambda: _scene_offsets(depth, conf, psi, rotation))
    return en.copy(), count.copy()


def _scene_offsets(depth, conf, psi, rotation):
    import cv2

    H, W = depth.shape
    d = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
    src = np.ascontiguousarray(d if conf.convention == "slice-loc" else pad_wrapped(d))
    out = np.full((conf.n, 2), np.nan)
    count = np.zeros(conf.n, dtype=np.int64)
    for i in range(conf.n):
        maps, border, az, elev = _slice_samples(W, H, conf, i, psi, rotation)
        # nearest, not bilinear: averaging a facade with the sky would invent depths
        rng_m = cv2.remap(src, *maps, cv2.INTER_NEAREST, borderMode=border).astype(np.float64)
        g = rng_m * np.cos(np.radians(elev))  # horizontal distance, m
        ok = rng_m > 0
        if conf.window_m is not None:
            ok &= g <= conf.window_m
        if ok.any():
            a = np.radians(az[ok])
            out[i] = (g[ok] * np.sin(a)).mean(), (g[ok] * np.cos(a)).mean()
            count[i] = int(ok.sum())
    return out, count


def scene_positions(depth, conf: SliceConf, cam_xy, meters_per_pixel: float, psi: float = 0.0,
                    tile_size: float = 640.0, rotation: float = 0.0):
    """Per-slice scene position ground truth (paper eqs. 1-4 and the mean over valid pixels).

    depth: (H, W) range along each viewing ray (m), 0 / non-finite = invalid (sky);
    cam_xy: camera pixel in the tile (px); psi: the panorama's heading (deg).
    Every slice pixel with valid depth is back-projected, laid on the ground plane, projected
    into the tile, and the projections are averaged (:func:`scene_offsets`). Points farther than
    ``conf.window_m`` (horizontal) are dropped. A slice with no valid pixel falls back to the
    point 80 px (at 640 px tile scale) from the camera along its central azimuth, as the
    reference does.

    Returns ``(xy (n, 2) px, valid_count (n,) int)``.
    """
    en, count = scene_offsets(depth, conf, psi, rotation)
    cam = np.asarray(cam_xy, dtype=np.float64)
    out = cam + np.stack([en[:, 0], -en[:, 1]], axis=1) / meters_per_pixel
    a = np.radians(slice_azimuths(conf.n, psi, conf.convention, rotation))
    fallback = cam + (80.0 * tile_size / 640.0) * np.stack([np.sin(a), -np.cos(a)], axis=1)
    return np.where(count[:, None] > 0, out, fallback), count


# --- reference rotation (paper, "Rotating Reference Image") -----------------------------------
def reference_rotation_deg(i: int, n: int, prior_heading: float = 0.0, target: float = 90.0) -> float:
    """Clockwise rotation (deg) that turns slice ``i``'s viewing direction (azimuth
    ``prior + 360 i/n``) to the fixed azimuth ``target`` in the rotated tile."""
    return (target - (prior_heading + 360.0 * i / n)) % 360.0


def _rot_matrix(angle_deg: float, size: float):
    """2 x 3 affine map of a clockwise rotation (in the image, y down) by ``angle`` about the
    tile centre ``(size/2, size/2)``."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    cx = cy = size / 2.0
    # clockwise on screen: (x, y) -> (c x - s y, s x + c y) about the centre
    return np.array([[c, -s, cx - c * cx + s * cy], [s, c, cy - s * cx - c * cy]])


def rotate_tile(tile, angle_deg: float):
    """The tile rotated clockwise by ``angle_deg`` about its centre (same size, black corners).

    A point at ``xy`` in the original is at ``rotate_points(xy, angle, S)`` in the result, and an
    azimuth ``a`` becomes ``a + angle``.
    """
    import cv2

    S = tile.shape[0]
    M = _rot_matrix(angle_deg, S)
    return cv2.warpAffine(tile, M, (tile.shape[1], S), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def rotate_points(xy, angle_deg: float, size: float):
    """(..., 2) points mapped by the clockwise rotation of :func:`rotate_tile`."""
    M = _rot_matrix(angle_deg, size)
    xy = np.asarray(xy, dtype=np.float64)
    return xy @ M[:, :2].T + M[:, 2]


def restore_points(xy, angle_deg: float, size: float):
    """Rotation restoration: points of the rotated tile back to the original tile frame."""
    return rotate_points(xy, -angle_deg, size)
