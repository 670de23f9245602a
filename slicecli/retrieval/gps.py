"""Rough GPS per query and GPS gating of retrieval.

GPS fixes come from a CSV ``query_id,lat,lon`` (deg) or are simulated from the true camera
positions: a fix = truth + an isotropic 2-D Gaussian offset with standard deviation
``noise_m`` metres per axis (east and north), drawn from ``numpy.random.default_rng(seed)``
in query order, converted to lat/lon by the local projection of :mod:`slicecli.geo`.

Gating modes (distance = haversine from the fix to the tile centre, R = 6371008.8 m):

* ``reject`` (the paper's "GPS-1km"): retrieval is unchanged; every retrieved row gets its
  distance to the fix and ``gps_ok = distance <= radius``; a query whose top-1 has
  ``gps_ok = false`` counts as a GPS rejection.
* ``restrict``: each query is searched only among the tiles within the radius of its fix
  (exact scores on that subset; queries with no tile in range get no rows). Metrics are then
  computed on the restricted databases (a positive outside the radius is a miss).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.geo import EARTH_RADIUS_M, haversine_m, local_to_latlon  # noqa: F401 (radius: one place)

GPS_MODES = ("reject", "restrict")


def read_gps_csv(path, query_ids):
    """Fixes for ``query_ids`` from a CSV with columns ``query_id,lat,lon``: (lat, lon) arrays.

    Extra rows (queries not in the split) are ignored; a missing query, a duplicate, a
    non-number or an out-of-range coordinate is a one-line error naming the file and line.
    """
    from slicecli.formats import parse_number, read_text_table

    path = Path(path)
    header, rows, lines, header_line = read_text_table(path, kind="GPS CSV")
    need = ("query_id", "lat", "lon")
    missing = [c for c in need if c not in header]
    if missing:
        raise SlicecliError(f"missing column(s) {', '.join(missing)}; need {','.join(need)} "
                            f"(found {','.join(header)})", path=path, line=header_line)
    col = {c: header.index(c) for c in need}
    fixes: dict = {}
    for rec, line in zip(rows, lines):
        if len(rec) != len(header):
            raise SlicecliError(f"expected {len(header)} fields, got {len(rec)}", path=path, line=line)
        qid = rec[col["query_id"]]
        where = dict(path=path, line=line, query=qid)
        lat = parse_number(rec[col["lat"]], "lat", where)
        lon = parse_number(rec[col["lon"]], "lon", where)
        if not (-90 <= lat <= 90 and -180 <= lon <= 180):
            raise SlicecliError(f"lat/lon ({lat}, {lon}) out of range", **where)
        if qid in fixes:
            raise SlicecliError(f"duplicate query_id (first on line {fixes[qid][2]})", **where)
        fixes[qid] = (lat, lon, line)
    absent = [q for q in query_ids if q not in fixes]
    if absent:
        raise SlicecliError(f"no GPS fix for {len(absent)} of {len(query_ids)} queries "
                            f"(first: {', '.join(absent[:3])})", path=path)
    lat = np.array([fixes[q][0] for q in query_ids], dtype=np.float64)
    lon = np.array([fixes[q][1] for q in query_ids], dtype=np.float64)
    return lat, lon


def simulate_gps(lat, lon, noise_m: float, seed: int = 0):
    """Noisy fixes: truth + N(0, noise_m^2) metres east and north, seeded."""
    lat = np.asarray(lat, dtype=np.float64)
    lon = np.asarray(lon, dtype=np.float64)
    if not np.isfinite(noise_m) or noise_m < 0:
        raise SlicecliError(f"--gps-noise-m must be a finite number >= 0, got {noise_m}")
    rng = np.random.default_rng(seed)
    off = rng.normal(0.0, float(noise_m), size=(len(lat), 2)) if noise_m > 0 else np.zeros((len(lat), 2))
    flat, flon = local_to_latlon(off[:, 0], off[:, 1], lat, lon)
    return np.asarray(flat, dtype=np.float64), np.asarray(flon, dtype=np.float64)


def write_gps_csv(path, query_ids, lat, lon, true_lat=None, true_lon=None):
    """Write the fixes used (``query_id,lat,lon`` [+ ``error_m`` to the truth]), atomically."""
    import csv

    from slicecli.atomic import atomic_open
    from slicecli.formats import float_text

    with atomic_open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(["query_id", "lat", "lon"] + (["error_m"] if true_lat is not None else []))
        err = haversine_m(lat, lon, true_lat, true_lon) if true_lat is not None else None
        for i, q in enumerate(query_ids):
            w.writerow([q, float_text(lat[i]), float_text(lon[i])] + ([float_text(err[i])] if err is not None else []))
    return Path(path)


def distances_to_tiles(gps_lat, gps_lon, tile_lat, tile_lon, ids):
    """Metres from each query's fix to the tiles ``ids`` (N, k) (-1 -> nan)."""
    ids = np.asarray(ids)
    ok = ids >= 0
    safe = np.where(ok, ids, 0)
    d = haversine_m(np.asarray(gps_lat)[:, None], np.asarray(gps_lon)[:, None],
                    np.asarray(tile_lat)[safe], np.asarray(tile_lon)[safe])
    return np.where(ok, d, np.nan)


def within_radius(gps_lat, gps_lon, tile_lat, tile_lon, radius_m: float):
    """A ``candidates(rows) -> (len(rows), M) bool`` function: tiles within ``radius_m`` of each fix."""
    gps_lat = np.asarray(gps_lat, dtype=np.float64)
    gps_lon = np.asarray(gps_lon, dtype=np.float64)
    tile_lat = np.asarray(tile_lat, dtype=np.float64)
    tile_lon = np.asarray(tile_lon, dtype=np.float64)

    def candidates(rows):
        rows = np.asarray(rows)
        return haversine_m(gps_lat[rows, None], gps_lon[rows, None], tile_lat[None], tile_lon[None]) <= radius_m

    return candidates


def restricted_search(q_emb, t_emb, k: int, candidates, *, chunk: int = 1024, progress=None, transform=None):
    """Exact top-``k`` per query among its candidate tiles only.

    Scores the chunk against all tiles (one (chunk, M) buffer), masks tiles outside each
    query's candidate set with -inf and keeps the k best (ties: lower tile index first).
    ``candidates`` None: every tile (the exact search of a score ``transform``, which maps a
    (chunk, M) float32 score block to another: :func:`slicecli.retrieval.neighbours.lift`).
    Returns (scores (N, k), ids (N, k)), padded with -inf / -1 when fewer candidates exist.
    """
    q_emb = np.ascontiguousarray(q_emb, dtype=np.float32)
    t_emb = np.ascontiguousarray(t_emb, dtype=np.float32)
    n, m = len(q_emb), len(t_emb)
    k = int(k)
    scores = np.full((n, k), -np.inf, np.float32)
    ids = np.full((n, k), -1, np.int64)
    kk = min(k, m)
    for a in range(0, n, max(1, int(chunk))):
        b = min(n, a + chunk)
        s = q_emb[a:b] @ t_emb.T
        if transform is not None:
            s = transform(s)
        if candidates is not None:
            s[~candidates(np.arange(a, b))] = -np.inf
        if kk < m:
            part = np.argpartition(-s, kk - 1, axis=1)[:, :kk]
        else:
            part = np.broadcast_to(np.arange(m), (b - a, m))
        ps = np.take_along_axis(s, part, axis=1)
        order = _order(ps, part)
        top = np.take_along_axis(part, order, axis=1)
        ts = np.take_along_axis(ps, order, axis=1)
        valid = np.isfinite(ts)
        scores[a:b, :kk] = np.where(valid, ts, -np.inf)
        ids[a:b, :kk] = np.where(valid, top, -1)
        if progress is not None:
            progress(b - a)
    return scores, ids


def _order(ps, part):
    """Per row: descending score, then ascending tile index."""
    out = np.empty(ps.shape, np.int64)
    for r in range(ps.shape[0]):
        out[r] = np.lexsort((part[r], -ps[r]))
    return out
