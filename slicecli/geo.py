"""Latitude/longitude <-> local metres.

Two tools, used consistently everywhere in the project:

* :func:`haversine_m` -- great-circle distance, for geographic distances (GPS gating, errors in m).
* :func:`latlon_to_local` / :func:`local_to_latlon` -- a local equirectangular projection around an
  origin: ``east = R * cos(lat0) * dlon``, ``north = R * dlat`` (angles in radians). It is exactly
  invertible, so a synthetic world laid out in metres and named in lat/lon reads back to the same
  metres. Over a few km its error against the sphere is far below a tile pixel (< 1e-3 relative).

All angles are in degrees at the interface; all distances in metres.
"""

from __future__ import annotations

import numpy as np

#: Mean Earth radius (IUGG R1), in metres. The one place the project states it (SPEC section 1).
EARTH_RADIUS_M = 6371008.8


def haversine_m(lat1, lon1, lat2, lon2):
    """Great-circle distance in metres between points given in degrees (broadcasts like numpy)."""
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dp = p2 - p1
    dl = np.radians(np.asarray(lon2, dtype=float) - np.asarray(lon1, dtype=float))
    a = np.sin(dp / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def latlon_to_local(lat, lon, lat0, lon0):
    """Local ``(east_m, north_m)`` of ``(lat, lon)`` around the origin ``(lat0, lon0)`` (degrees)."""
    k = np.pi / 180.0 * EARTH_RADIUS_M
    east = (np.asarray(lon, dtype=float) - lon0) * k * np.cos(np.radians(lat0))
    north = (np.asarray(lat, dtype=float) - lat0) * k
    return east, north


def local_to_latlon(east_m, north_m, lat0, lon0):
    """Inverse of :func:`latlon_to_local`: ``(lat, lon)`` in degrees of a local offset in metres."""
    k = np.pi / 180.0 * EARTH_RADIUS_M
    lat = lat0 + np.asarray(north_m, dtype=float) / k
    lon = lon0 + np.asarray(east_m, dtype=float) / (k * np.cos(np.radians(lat0)))
    return lat, lon


def latlon_to_tile_pixel(lat, lon, tile_lat, tile_lon, meters_per_pixel: float, tile_size: int):
    """Pixel ``(x, y)`` (SPEC tile frame: x east, y south, centre ``S/2``) of a point in a tile.

    The tile is north-up, centred at ``(tile_lat, tile_lon)``, ``tile_size`` px square at
    ``meters_per_pixel``. Uses the local projection around the tile centre.
    """
    east, north = latlon_to_local(lat, lon, tile_lat, tile_lon)
    half = tile_size / 2.0
    return half + east / meters_per_pixel, half - north / meters_per_pixel
