"""``csv``: precomputed slice poses from a SPEC 5.2 CSV (any external model plugs in)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.estimators.base import Estimator, PairInput, SlicePoses


@dataclass
class CsvSettings:
    """``--estimator-set`` keys of the csv estimator."""

    path: str | None = None  # the slice-pose CSV (SPEC 5.2)


class CsvEstimator(Estimator):
    """Precomputed slice poses, looked up by (query_id, ref_id); a file without ``ref_id``
    applies to any reference. No single-shot pose."""

    name = "csv"
    needs_images = False

    def __init__(self, conf=None):
        from slicecli.config import check_keys
        from slicecli.formats import read_slice_poses

        path = CsvSettings(**check_keys(CsvSettings, conf, "csv estimator")).path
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
