"""Training inputs and targets of the bev-net family, precomputed once per training run.

**Inputs** (per panorama, :func:`precompute`): its ``n`` slices projected to bird's-eye views
by bev's own projection (:func:`slicecli.estimators.bev.slice_bev_maps`,
:func:`~slicecli.estimators.bev.project_bev`, the same anti-aliasing), each looking north in
its own frame, as bev's locally normalised Lab (``(n, 3, T, T)``, ``T = 2 R + 1``, ``R =
ceil(range_m / res_m)``) with the footprint mask ``(T, T)``; and tiles at ``res_m`` m per cell
(``(3, Sc, Sc)``, ``Sc = round(S * mpp / res_m)`` as bev's level): the positive and up to
``negatives`` hard negatives (:mod:`slicecli.learned.negatives`: up to ``near`` retrieval near
misses first, then ring neighbours; drawn by RNG ``(seed, i)``), each with the camera
cell in its grid. Everything the network does afterwards (CNNs, template rotation,
correlation) is in the training step.

**Cells.** A stored-tile pixel ``p`` is at cell ``(p + 0.5) Sc / S - 0.5`` (the centre-aligned
resize of ``cv2.resize``; bev's search reports ``x = (cell + 0.5) S / Sc - 0.5``).

**Targets** (:func:`targets`, closed form). Slice ``i`` looks along azimuth ``a_i = psi + 360 i
/ n`` (``psi``: the panorama's heading). The search window is bev's: headings ``a_i + u + step
j``, ``j = -J..J`` (``J = floor(window / step)``, ``u``: the prior's error, ``U(+-noise)`` per
panorama as localize draws it), so the true heading bin is ``j* = argmin |u + step j|``. The
anchor is the camera cell (``supervision = camera``) or the slice's scene point (``scene``, the
paper's): the camera cell plus the footprint centroid turned to ``a_i`` (the point bev reports).
The target is the anchor's cell in bin ``j*`` when that cell lies in the tile, else the
softmax's "no match" (the hard negatives, whose camera is outside the tile by more than
``margin`` of a side, and positives whose scene point falls off the tile).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slicecli.estimators.bev import grid_cells


@dataclass
class PanoBev:
    """One training panorama, precomputed (module doc): ``templates (n, 3, T, T)`` float16,
    ``mask (T, T)``, ``azimuth (n,)`` deg, ``centroid (2,)`` cells (footprint centroid offset,
    looking north), ``tiles (k, 3, Sc, Sc)`` float16 (0: the positive), ``cams (k, 2)`` camera
    cells (x, y) in each tile's grid."""

    templates: np.ndarray
    mask: np.ndarray
    azimuth: np.ndarray
    centroid: np.ndarray
    tiles: np.ndarray
    cams: np.ndarray


def to_cell(px, S: int, Sc: int):
    """Stored-tile px (..., 2) -> cell coordinates of the ``Sc``-cell grid (centre aligned)."""
    return (np.asarray(px, dtype=np.float64) + 0.5) * (Sc / S) - 0.5


def tile_input(tile_u8, mpp: float, net):
    """(S, S, 3) uint8 tile -> (3, Sc, Sc) float32: resized to ``res_m`` and bev's Lab features."""
    import cv2

    from slicecli.estimators.bev import LabFeatures

    Sc = grid_cells(tile_u8.shape[0], mpp, net.res_m)
    small = cv2.resize(tile_u8, (Sc, Sc), interpolation=cv2.INTER_AREA)
    return LabFeatures(net.norm_sigma_m).tile(small, net.res_m, "lab")


def slice_inputs(pano_u8, slicing, cam_h: float, net):
    """A panorama -> ``(templates (n, 3, T, T) float32, mask (T, T))``: its slices' BEVs as bev
    builds them (module doc)."""
    from dataclasses import replace

    from slicecli.estimators.bev import LabFeatures, antialiased, project_bev, slice_bev_maps
    from slicecli.slicing import make_slices

    sc = replace(slicing, size=net.slice_size)
    slices = make_slices(pano_u8, sc)
    R = int(math.ceil(net.range_m / net.res_m))
    maps = slice_bev_maps(R, net.res_m, float(cam_h), net.slice_size, sc.hfov, sc.vfov, sc.pitch, net.min_range_m)
    bevs, mask = project_bev(antialiased(slices), maps, pad=False)
    lab = LabFeatures(net.norm_sigma_m)
    return np.stack([lab.template(b, mask, net.res_m, "lab") for b in bevs]), mask


def pick_negatives(pool, negatives: int, near: int, rng) -> list:
    """``negatives`` tiles of a panorama's pool (:class:`~slicecli.learned.negatives.NegativeTile`):
    up to ``near`` near misses (Slice-Loc's own false positives first, then the retrieval's), then
    ring neighbours, each kind drawn without replacement by ``rng``; fewer when the pool is short.
    (A pool without false positives draws as before they existed: ``permutation(0)`` draws nothing.)"""
    fooled = [t for t in pool if t.kind == "sliceloc"]
    retr = [t for t in pool if t.kind == "retrieval"]
    ring = [t for t in pool if t.kind == "ring"]
    k = max(0, min(near, negatives))
    pick = [fooled[j] for j in rng.permutation(len(fooled))[:k]]
    pick += [retr[j] for j in rng.permutation(len(retr))[:k - len(pick)]]
    return pick + [ring[j] for j in rng.permutation(len(ring))[:negatives - len(pick)]]


def precompute(records, slicing, net, cam_heights: dict, pools=None, negatives: int = 2, seed: int = 0,
               progress=None, near: int = 1) -> list:
    """One :class:`PanoBev` per record (module doc). ``cam_heights``: {city: m}; ``pools``:
    {(city, query_id): [NegativeTile]} or None; ``near``: how many of the ``negatives`` are
    retrieval near misses (when the pool has them); ``progress``: a callable(i) per record, or None."""
    from slicecli.estimators.bev import BevMatcher
    from slicecli.images import read_image
    from slicecli.slicing import slice_azimuths

    out = []
    for i, rec in enumerate(records):
        tmpl, mask = slice_inputs(read_image(rec.pano_path, "panorama"), slicing, cam_heights[rec.city], net)
        S, mpp = rec.tile_size, rec.meters_per_pixel
        Sc = grid_cells(S, mpp, net.res_m)
        tiles = [tile_input(read_image(rec.tile_path, "tile"), mpp, net)]
        cams = [to_cell([rec.cam_x, rec.cam_y], S, Sc)]
        pool = list((pools or {}).get((rec.city, rec.query_id), []))
        if pool and negatives > 0:
            for t in pick_negatives(pool, negatives, near, np.random.default_rng([int(seed), i])):
                tiles.append(tile_input(read_image(t.path, "tile"), mpp, net))
                cams.append(to_cell(np.array([rec.cam_x, rec.cam_y]) + np.asarray(t.offset), S, Sc))
        az = slice_azimuths(len(tmpl), rec.heading) % 360.0
        out.append(PanoBev(tmpl.astype(np.float16), mask.astype(np.float32), np.asarray(az, np.float64),
                           BevMatcher.centroid(mask, 0.0), np.stack(tiles).astype(np.float16), np.stack(cams)))
        if progress:
            progress(i)
    return out


def turn(offset, az_deg):
    """Offsets (2,) (x, y; looking north, y down) turned clockwise by ``az_deg`` (...,) -> (..., 2),
    as :meth:`slicecli.estimators.bev.BevMatcher.centroid` turns the footprint centroid."""
    a = np.radians(np.asarray(az_deg, dtype=np.float64))
    dx, dy = float(offset[0]), float(offset[1])
    return np.stack([np.cos(a) * dx - np.sin(a) * dy, np.sin(a) * dx + np.cos(a) * dy], axis=-1)


def heading_window(window_deg: float, step: float) -> int:
    """``J``: bev searches ``prior + step j``, ``j = -J..J`` (its ``floor(window / step)``)."""
    return max(1, int(math.floor(window_deg / step)))


def targets(cam, azimuth, centroid, u: float, step: float, J: int, Sc: int, supervision: str):
    """The training targets of one panorama's slices against one tile (module doc).

    cam (2,) camera cell (x, y); azimuth (n,) true viewing azimuths (deg); centroid (2,) cells;
    u: the prior's error (deg). Returns ``cands (n, 2J+1)`` searched azimuths (deg), ``j_star (n,)``,
    ``anchor (n, 2)`` cells (float), ``cell (n, 2)`` int (x, y), ``match (n,)`` bool.
    """
    azimuth = np.asarray(azimuth, dtype=np.float64)
    js = np.arange(-J, J + 1)
    cands = azimuth[:, None] + u + step * js[None]
    d = np.abs((u + step * js + 180.0) % 360.0 - 180.0)
    j_star = np.full(len(azimuth), int(np.argmin(d)))
    anchor = np.repeat(np.asarray(cam, dtype=np.float64)[None], len(azimuth), axis=0)
    if supervision == "scene":
        anchor = anchor + turn(centroid, azimuth)
    cell = np.round(anchor).astype(np.int64)
    match = ((cell >= 0) & (cell < Sc)).all(axis=1)
    return cands, j_star, anchor, cell, match
