"""``oracle``: slice poses from the truth plus a configurable noise and outlier model.

For experiments and tests that need per-slice poses with known ground truth, without images:
slice ``k`` of a camera at ``cam`` with heading ``psi`` sees a scene point at distance ``d_k``
along azimuth ``psi + 360 k / n``; the oracle perturbs it with Gaussian position noise, the
per-slice heading with Gaussian heading noise, and replaces a share of slices by outliers drawn
uniformly in the tile (a slice matched to the wrong place). A query whose reference is wrong
gets outliers only.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, replace

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.estimators.base import Estimator, PairInput, SingleShot, SlicePoses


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


class OracleEstimator(Estimator):
    """Truth + noise: needs ``truth['scene']`` or the camera (scene points drawn along the rays)."""

    name = "oracle"
    needs_images = False

    def __init__(self, conf=None, seed: int = 0):
        from slicecli.config import check_keys

        d = check_keys(OracleConf, conf, "oracle", extra=("seed",))
        seed = int(d.pop("seed", seed))
        self.conf = OracleConf(**d)
        self.seed = seed

    def run(self, item: PairInput, single_shot: bool = True):
        if item.truth is None:
            raise SlicecliError("the oracle estimator needs ground truth for every pair", query=item.query_id)
        # a per-pair seed: results do not depend on the order or the subset of pairs run
        rng = np.random.default_rng([self.seed, zlib.crc32(f"{item.query_id}|{item.ref_id}".encode())])
        conf = replace(self.conf, n=item.slicing.n, tile_size=float(item.truth.get("tile_size", self.conf.tile_size)))
        cam = np.array([[item.truth["x"], item.truth["y"]]])
        xy, hd, out = oracle_slice_poses(cam, np.array([item.truth["heading"]]), conf, rng,
                                         wrong_reference=np.array([item.wrong_reference]))
        poses = SlicePoses(xy[0], hd[0], np.where(out[0], 0.0, 1.0))
        ss = None
        if single_shot:
            noise = rng.normal(0.0, conf.sigma_px, 2)
            bad = item.wrong_reference or rng.random() < conf.outlier_rate
            x, y = (rng.uniform(0, conf.tile_size, 2) if bad else cam[0] + noise)
            ss = SingleShot(float(x), float(y), float(hd[0].mean() % 360.0), 0.0 if bad else 1.0)
        return poses, ss
