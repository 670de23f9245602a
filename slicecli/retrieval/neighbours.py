"""Scores lifted by the tile's grid neighbours (issue 32): a query seen from inside a block of
overlapping tiles matches several of them, a look-alike far away usually one.

The aerial tiles of VIGOR-style datasets lie on a grid with a stride of half a tile, so the
camera lies in its positive and in up to three overlapping semi-positives, all grid neighbours of
the positive. For a query ``q`` and tile ``j`` with neighbours ``N(j)`` (the up to 8 tiles one
grid step away, :func:`grid_neighbours`):

    score'(q, j) = (score(q, j) + weight * mean of the ``top`` largest score(q, n), n in N(j))
                   / (1 + weight)

A tile with fewer than ``top`` neighbours averages the ones it has; a tile with none keeps its
own score. The division keeps the scale of a cosine similarity (and ``weight = 0`` the plain
score, Sample4Geo's). Pure numpy over one (queries, tiles) score block; exact float32 (the
block's rows are independent, so the result does not depend on the chunking).
"""

from __future__ import annotations

import numpy as np

#: Grid neighbours kept per tile: the 8 of a regular grid.
MAX_NEIGHBOURS = 8


def grid_neighbours(lat, lon) -> np.ndarray:
    """(M, 8) int64 tile indices: each tile's neighbours one grid step away, -1 padded.

    lat, lon: (M,) tile centres (deg). The grid step is the median over tiles of the L-inf
    distance (m, local metres around the centroid) to the nearest other tile; a neighbour lies
    at an L-inf distance in (0.5, 1.5) steps. More than 8 such tiles (an irregular grid): the 8
    nearest (Euclidean; ties by index)."""
    from scipy.spatial import cKDTree

    from slicecli.geo import latlon_to_local

    lat, lon = np.asarray(lat, float), np.asarray(lon, float)
    m = len(lat)
    out = np.full((m, MAX_NEIGHBOURS), -1, np.int64)
    if m < 2:
        return out
    e, n = latlon_to_local(lat, lon, np.full(m, lat.mean()), np.full(m, lon.mean()))
    xy = np.column_stack([e, n])
    tree = cKDTree(xy)
    d1, _ = tree.query(xy, k=2, p=np.inf)
    step = float(np.median(d1[:, 1]))
    if not step > 0:
        return out
    for i, js in enumerate(tree.query_ball_point(xy, 1.5 * step, p=np.inf)):
        js = np.asarray(js, np.int64)
        d_inf = np.abs(xy[js] - xy[i]).max(axis=1)
        js = js[(d_inf > 0.5 * step) & (d_inf < 1.5 * step)]
        if len(js) > MAX_NEIGHBOURS:
            d2 = ((xy[js] - xy[i]) ** 2).sum(axis=1)
            js = js[np.lexsort((js, d2))[:MAX_NEIGHBOURS]]
        js = np.sort(js)
        out[i, :len(js)] = js
    return out


def lift(scores, neighbours, *, weight: float, top: int) -> np.ndarray:
    """score' of the module docstring for one block: ``scores`` (c, M) float32, ``neighbours``
    (M, 8) from :func:`grid_neighbours`; returns a new (c, M) float32 array. ``weight`` >= 0,
    ``top`` in 1..8. Memory: one (c, M, 8) float32 buffer."""
    s = np.asarray(scores, np.float32)
    if weight == 0:
        return s.copy()
    nb = np.asarray(neighbours, np.int64)
    has = nb >= 0
    g = np.where(has[None], s[:, np.maximum(nb, 0)], np.float32(-np.inf))  # (c, M, 8)
    g = -np.sort(-g, axis=2)[:, :, :top]  # the top largest, descending; -inf where missing
    cnt = np.minimum(has.sum(axis=1), top).astype(np.float32)  # (M,)
    g = np.where(np.isfinite(g), g, np.float32(0))
    total = g[:, :, 0].copy()
    for k in range(1, g.shape[2]):  # elementwise, in order: no reduction whose order could vary by CPU
        total += g[:, :, k]
    mean = np.where(cnt[None] > 0, total / np.maximum(cnt, 1)[None], s)
    w = np.float32(weight)
    return ((s + w * mean) / (np.float32(1) + w)).astype(np.float32)
