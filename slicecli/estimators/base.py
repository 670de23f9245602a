"""The types every slice-pose estimator shares: its input (:class:`PairInput`), its outputs
(:class:`SlicePoses`, :class:`SingleShot`) and the protocol (:class:`Estimator`).

An estimator turns one (panorama, tile) pair into per-slice poses and, where it can, a
single-shot camera pose for the whole panorama (the baseline). Batched estimators (the learned
ones: one forward pass for the slices of several pairs) set ``batched = True``, override
:meth:`Estimator.run_many` and say how many pairs a call should get
(:meth:`Estimator.pairs_per_call`); the image stage hands them that many per call. Estimators
that share a query's work between its candidate tiles (``bev``, ``bev-net``) set
``groups_by_query = True``: the stage's chunks then hold whole queries.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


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
    """One pair's per-slice poses: scene point ``xy (n, 2)`` tile px, camera heading ``(n,)``
    deg, ``score (n,)`` (higher is better; NaN when the source has none), ``extra`` raw outputs."""

    xy: np.ndarray  # (n, 2) tile px
    heading: np.ndarray  # (n,) deg
    score: np.ndarray  # (n,)
    extra: dict = field(default_factory=dict)


@dataclass
class SingleShot:
    """One camera pose for the whole panorama: ``x, y`` tile px, ``heading`` deg, ``score``."""

    x: float
    y: float
    heading: float
    score: float


class Estimator:
    """The estimator protocol (subclass it; :mod:`slicecli.estimators` builds them by name).

    ``name``: the registry name; ``needs_images``: whether :class:`PairInput` must carry the
    panorama and the tile; ``batched``: whether :meth:`run_many` gains from several pairs at
    once. ``__init__(conf)`` takes the ``--estimator-set`` dict (unknown keys are errors).
    """

    name = ""
    needs_images = True
    batched = False
    #: whether :meth:`run_many` shares a query's work between its pairs: the localize stage then
    #: hands a worker whole queries, packed with those that share their tiles
    groups_by_query = False

    @classmethod
    def pairs_per_call(cls, conf: dict | None) -> int:
        """Pairs the stage hands one :meth:`run_many` call when ``--batch`` is not given, for the
        ``--estimator-set`` settings ``conf``: 1 here (pair by pair); a learned estimator says
        how many its forward pass takes on its device."""
        return 1

    def run(self, item: PairInput, single_shot: bool = True):
        """(SlicePoses, SingleShot or None) of one pair."""
        raise NotImplementedError

    def run_many(self, items, single_shot: bool = True):
        """list of PairInput -> list of (SlicePoses, SingleShot or None), in order."""
        return [self.run(it, single_shot) for it in items]
