"""Slice-pose estimators: a registry by name with one interface (:mod:`slicecli.estimators.base`).

An estimator turns one (panorama, tile) pair into per-slice poses — scene point ``xy (n, 2)``
in tile px, camera-heading estimate ``heading (n,)`` in deg and a ``score (n,)`` — and, where it
can, a single-shot camera pose for the whole panorama (the baseline).

* ``bev``    training-free BEV template matching (:mod:`slicecli.estimators.bev`)
* ``csv``    precomputed slice poses (SPEC 5.2), any external model plugs in (:mod:`slicecli.estimators.csv`)
* ``oracle`` the truth plus a configurable noise and outlier model (:mod:`slicecli.estimators.oracle`)
* ``ccvpe``  this project's CCVPE-style slice network (:mod:`slicecli.learned.ccvpe.estimator`)
* ``bev-net`` bev's search on learned features (:mod:`slicecli.learned.bevnet.estimator`; the
  shipped ``bev_net_v3_30m`` model is its default weights: ``models.catalog.DEFAULT_WEIGHTS``)
* ``slice-loc`` the published Slice-Loc model and its public inference pipeline
  (:mod:`slicecli.learned.sliceloc.estimator`; released checkpoints load strictly)

The registry holds ``"module:Class"`` names: importing it imports no estimator (the learned
ones need torch); resolving a name imports that estimator's module only.
"""

from __future__ import annotations

from slicecli.estimators.base import Estimator, PairInput, SingleShot, SlicePoses
from slicecli.estimators.registry import REGISTRY, estimator_class, estimator_names, get_estimator

__all__ = ["Estimator", "PairInput", "SingleShot", "SlicePoses", "REGISTRY", "estimator_class", "estimator_names",
           "get_estimator"]
