"""Slice-pose estimators: a registry by name with one interface.

An estimator turns one (panorama, tile) pair into per-slice poses — scene point ``xy (n, 2)``
in tile px, camera-heading estimate ``heading (n,)`` in deg and a ``score (n,)`` — and, where it
can, a single-shot camera pose for the whole panorama (the baseline).

* ``bev``    training-free BEV template matching (:mod:`slicecli.estimators.bev`)
* ``csv``    precomputed slice poses (SPEC 5.2), any external model plugs in
* ``oracle`` the truth plus a configurable noise and outlier model (:mod:`slicecli.oracle`)
* ``ccvpe``  this project's learned slice network (:mod:`slicecli.learned.estimator`)
* ``slice-loc`` the published Slice-Loc model and its public inference pipeline
  (:mod:`slicecli.learned.sliceloc_pipeline`; released checkpoints load strictly)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from slicecli.errors import SlicecliError


@dataclass
class PairInput:
    """One (query, reference) pair as the estimators see it.

    pano: (H, W, 3) uint8 BGR, already rolled by the orientation noise (its centre column faces
    the unknown true heading); tile: (S, S, 3) uint8 BGR; prior_heading/window_deg: the search
    range of the camera heading (deg); truth: optional dict with ``x, y, heading`` (tile px, deg)
    and ``scene (n, 2)`` per-slice scene points (tile px), used by ``oracle`` only.
    """

    query_id: str
    ref_id: str
    pano: np.ndarray | None
    tile: np.ndarray | None
    meters_per_pixel: float
    cam_height_m: float
    prior_heading: float
    window_deg: float
    slicing: object  # SliceConf
    truth: dict | None = None
    wrong_reference: bool = False


@dataclass
class SlicePoses:
    xy: np.ndarray  # (n, 2) tile px
    heading: np.ndarray  # (n,) deg
    score: np.ndarray  # (n,)
    extra: dict = field(default_factory=dict)


@dataclass
class SingleShot:
    x: float
    y: float
    heading: float
    score: float


class BevEstimator:
    name = "bev"
    needs_images = True

    def __init__(self, conf=None):
        from slicecli.estimators.bev import BevConf

        self.conf = conf if isinstance(conf, BevConf) else BevConf.from_dict(conf)
        self._matchers = {}

    def _matcher(self, item):
        from slicecli.estimators.bev import BevMatcher

        key = (item.meters_per_pixel, item.cam_height_m)
        if key not in self._matchers:
            self._matchers[key] = BevMatcher(self.conf, *key)
        return self._matchers[key]

    def run(self, item: PairInput, single_shot: bool = True):
        from dataclasses import replace

        from slicecli.slicing import make_slices

        m = self._matcher(item)
        tf = m.tile_features(item.tile)
        sc = replace(item.slicing, size=self.conf.slice_size)
        slices = make_slices(item.pano, sc)
        tm = m.slice_templates(slices, sc.hfov, sc.vfov, sc.pitch)
        offs = 360.0 * np.arange(sc.n) / sc.n
        r = m.match(tf, tm, offs, item.prior_heading, item.window_deg)
        cam = np.stack([r["x"], r["y"]], axis=1)
        poses = SlicePoses(cam + r["centroid"], r["heading"], r["score"], {"camera": cam})
        ss = None
        if single_shot:
            s = m.match(tf, m.pano_template(item.pano), np.zeros(1), item.prior_heading, item.window_deg)
            ss = SingleShot(float(s["x"][0]), float(s["y"][0]), float(s["heading"][0]), float(s["score"][0]))
        return poses, ss


class OracleEstimator:
    """Truth + noise: needs ``truth['scene']`` or the camera (scene points drawn along the rays)."""

    name = "oracle"
    needs_images = False

    def __init__(self, conf=None, seed: int = 0):
        from slicecli.config import check_keys
        from slicecli.oracle import OracleConf

        d = check_keys(OracleConf, conf, "oracle", extra=("seed",))
        seed = int(d.pop("seed", seed))
        self.conf = OracleConf(**d)
        self.seed = seed

    def run(self, item: PairInput, single_shot: bool = True):
        import zlib
        from dataclasses import replace

        from slicecli.oracle import oracle_slice_poses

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


class CsvEstimator:
    """Precomputed slice poses from a SPEC 5.2 CSV, looked up by (query_id, ref_id)."""

    name = "csv"
    needs_images = False

    def __init__(self, conf=None):
        from slicecli.formats import read_slice_poses

        d = dict(conf or {})
        path = d.pop("path", None)
        if d:
            raise SlicecliError(f"unknown csv estimator setting(s) {', '.join(sorted(d))}; known: path")
        if not path:
            raise SlicecliError("the csv estimator needs --estimator-set path=POSES.csv")
        sp = read_slice_poses(path)
        self.path = sp.path
        self.table = {(q.query_id, q.ref_id): q for q in sp.queries}
        self.by_query = {}
        for q in sp.queries:
            self.by_query.setdefault(q.query_id, q)
        self.has_refs = any(q.ref_id for q in sp.queries)

    def run(self, item: PairInput, single_shot: bool = True):
        q = self.table.get((item.query_id, item.ref_id))
        if q is None and not self.has_refs:  # a file without ref_id applies to any reference
            q = self.by_query.get(item.query_id)
        if q is None:
            raise SlicecliError(f"no slice poses for query {item.query_id} (ref {item.ref_id or '-'})", path=self.path)
        score = q.score if q.score is not None else np.full(len(q.heading), math.nan)
        return SlicePoses(q.xy, q.heading, score), None


def _ccvpe(conf=None):
    """The learned slice network (torch): imported only when asked for."""
    from slicecli.learned.estimator import LearnedSliceEstimator

    return LearnedSliceEstimator(conf)


def _sliceloc(conf=None):
    """The published Slice-Loc model (torch, efficientnet-pytorch): imported only when asked for."""
    from slicecli.learned.sliceloc_pipeline import SliceLocEstimator

    return SliceLocEstimator(conf)


REGISTRY = {"bev": BevEstimator, "csv": CsvEstimator, "oracle": OracleEstimator, "ccvpe": _ccvpe,
            "slice-loc": _sliceloc}
# estimators whose ``run_many`` gains from seeing several pairs at once (one forward pass)
BATCHED = {"ccvpe", "slice-loc"}


def get_estimator(name: str, conf: dict | None = None):
    if name not in REGISTRY:
        raise SlicecliError(f"unknown estimator {name!r}; known: {', '.join(sorted(REGISTRY))}")
    return REGISTRY[name](conf)
