"""Oracle slice poses: the truth plus a configurable noise and outlier model.

For experiments and tests that need per-slice poses with known ground truth, without images:
slice ``k`` of a camera at ``cam`` with heading ``psi`` sees a scene point at distance ``d_k``
along azimuth ``psi + 360 k / n``; the oracle perturbs it with Gaussian position noise, the
per-slice heading with Gaussian heading noise, and replaces a share of slices by outliers drawn
uniformly in the tile (a slice matched to the wrong place). A query whose reference is wrong
gets outliers only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class OracleConf:
    """Units: px (tile) and deg. ``dist_px`` is the range of scene distances from the camera."""

    n: int = 12
    tile_size: float = 640.0
    dist_px: tuple = (40.0, 160.0)
    sigma_px: float = 4.0
    sigma_heading_deg: float = 3.0
    outlier_rate: float = 0.15


def oracle_slice_poses(cam, psi, conf: OracleConf, rng, wrong_reference=None):
    """Noisy slice poses for cameras ``cam`` (Q, 2) px with headings ``psi`` (Q,) deg.

    wrong_reference: optional (Q,) bool; those queries get pure outliers (random points and
    headings), as a slice model matched against the wrong tile would.
    Returns ``xy (Q, n, 2)`` px, ``heading (Q, n)`` deg, ``outlier (Q, n)`` bool.
    """
    cam = np.asarray(cam, float)
    psi = np.asarray(psi, float)
    Q, n = len(cam), conf.n
    az = np.deg2rad(psi[:, None] + 360.0 * np.arange(n) / n)
    u = np.stack([np.sin(az), -np.cos(az)], axis=-1)
    d = rng.uniform(*conf.dist_px, (Q, n))
    xy = cam[:, None, :] + d[..., None] * u + rng.normal(0.0, conf.sigma_px, (Q, n, 2))
    hd = psi[:, None] + rng.normal(0.0, conf.sigma_heading_deg, (Q, n))
    out = rng.random((Q, n)) < conf.outlier_rate
    if wrong_reference is not None:
        out |= np.asarray(wrong_reference, bool)[:, None]
    k = int(out.sum())
    xy[out] = rng.uniform(0.0, conf.tile_size, (k, 2))
    hd[out] = rng.uniform(0.0, 360.0, k)
    return xy, np.mod(hd, 360.0), out
