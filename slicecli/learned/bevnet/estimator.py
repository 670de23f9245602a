"""``--estimator bev-net``: bev's search on learned features (:class:`~slicecli.learned.bevnet.model.BevNet`).

Per pair exactly the ``bev`` estimator's path (:class:`slicecli.estimators.bev.BevMatcher`: the
slices' flat-ground BEVs, every camera cell and the heading grid by FFT correlation, heading
halvings and the sub-cell parabola; the scene point = camera + the footprint centroid turned to
the heading), on one grid of the checkpoint's ``res_m`` (coarse = fine level), with the
network's features instead of Lab (:class:`LearnedFeatures`). The layout is not consulted
(metres per pixel and camera height come with the pair), so it runs on DReSS-D as on VIGOR.

**No match.** Per slice ``p = p(no match)`` from the log-sum-exp of the scaled coarse scores over
every searched heading and cell and the learned no-match logit, the softmax it was trained with
(:func:`~slicecli.learned.bevnet.model.no_match_probability`); its match logit ``z = LSE - b``
(nats, ``p = sigmoid(-z)``). With ``no_match = null`` (the default) a slice with ``p >=
match_threshold`` (0.5) gets a scene point drawn uniformly in the tile
(:func:`slicecli.learned.negatives.null_points`: what the NFA's background model assumes of a
slice without evidence; heading kept); ``keep``: the argmax regardless. Score: ``1 - p``.

**Calibration** (``calibration = CAL.json``, :class:`~slicecli.estimators.match.MatchCalibration`,
written by ``slicecli calibrate --match`` on validation cities): ``p`` is the calibrated ``1 -
sigmoid(a z + a_peak peak + c)`` and ``match_threshold`` the calibration's unless given; the score is the
calibrated ``p(match)``.

``extra`` holds ``camera``, ``ncc`` (bev's fine-level score), ``p_no_match``, ``no_match`` (the
replaced slices), and the evidence LOC.poses.csv keeps: ``raw_xy`` (each slice's own scene
point, before a replacement), ``match_logit`` (``z``, uncalibrated) and ``match_peak`` (the best
cell's log share of the softmax, <= 0).

Settings (``--estimator-set``): ``weights`` (required), ``threads``, ``no_match``,
``match_threshold``, ``calibration``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.estimators.base import SlicePoses
from slicecli.estimators.bev import BevEstimator


@dataclass
class BevNetSettings:
    """``--estimator-set`` keys of the bev-net estimator (module doc)."""

    weights: str | None = None
    threads: int | None = None
    no_match: str = "null"  # null | keep
    match_threshold: float | None = None  # None: the calibration's, else 0.5
    calibration: str | None = None  # CAL.json (slicecli calibrate --match)


class LearnedFeatures:
    """bev's features object (:class:`~slicecli.estimators.bev.LabFeatures`' interface) from a
    BevNet: bev's Lab features of the tile / BEV through the network's branch (float32, CPU)."""

    def __init__(self, model):
        from slicecli.estimators.bev import LabFeatures

        self.model = model
        self.lab = LabFeatures(model.conf.norm_sigma_m)

    def tile(self, img_u8, res_m, mode):
        import torch

        x = torch.from_numpy(self.lab.tile(img_u8, res_m, mode))[None]
        with torch.no_grad():
            return self.model.tile_features(x)[0].numpy().astype(np.float32)

    def template(self, bev_u8, mask, res_m, mode):
        import torch

        x = torch.from_numpy(self.lab.template(bev_u8, mask, res_m, mode))[None]
        with torch.no_grad():
            return self.model.template_features(x, torch.from_numpy(mask)[None])[0].numpy().astype(np.float32)

    @staticmethod
    def spectra(conj_fft):
        """The templates' conjugate spectra (M, C, N, N2) complex64 -> a torch tensor (N N2, C, M):
        per frequency the matrix that :meth:`contract` multiplies (once per query)."""
        import torch

        M, C = conj_fft.shape[:2]
        return torch.from_numpy(np.ascontiguousarray(conj_fft.reshape(M, C, -1).transpose(2, 1, 0)))

    @staticmethod
    def contract(tile_fft, spectra):
        """bev's channel sum of the cross-power spectra (:meth:`LabFeatures.contract`) as one
        batched matrix product over the frequencies: per frequency the tile's (1, C) row times
        the (C, M) templates. The tile's numbers do not depend on the other tiles (one product
        per tile); they differ from bev's elementwise sum by the float32 rounding of an 8-term
        sum taken in another order (~1e-7 relative)."""
        import torch

        C, N, N2 = tile_fft.shape
        a = torch.from_numpy(np.ascontiguousarray(tile_fft.reshape(C, -1).T))[:, None, :]
        out = torch.matmul(a, spectra)[:, 0, :]  # (N N2, M)
        return np.ascontiguousarray(out.numpy().T).reshape(-1, N, N2)


class BevNetEstimator(BevEstimator):
    """The bev-net family as a slice-pose estimator (module doc); bev's grouping by query and
    its caches (:class:`~slicecli.estimators.bev.BevEstimator`)."""

    name = "bev-net"
    needs_images = True

    def __init__(self, conf=None):
        import torch

        from slicecli.config import check_keys, check_types
        from slicecli.learned.bevnet.model import load_bevnet

        st = BevNetSettings(**check_keys(BevNetSettings, conf, "bev-net estimator"))
        check_types(st, "bev-net estimator")
        if not st.weights:
            raise SlicecliError("the bev-net estimator needs --estimator-set weights=W.pt")
        if st.threads:
            torch.set_num_threads(st.threads)
        self.calibration = None
        if st.calibration:
            from slicecli.estimators.match import MatchCalibration

            self.calibration = MatchCalibration.read(st.calibration)
        mt = st.match_threshold if st.match_threshold is not None else (
            self.calibration.match_threshold if self.calibration is not None else 0.5)
        self.no_match, self.match_threshold = st.no_match, float(mt)
        if not 0.0 < self.match_threshold <= 1.0:  # nan too: 0 would draw every slice's point
            raise SlicecliError(f"bev-net estimator: match_threshold must be in (0, 1], got {mt!r}")
        if self.no_match not in ("null", "keep"):
            raise SlicecliError(f"bev-net estimator: no_match must be null or keep, got {self.no_match!r}")
        if self.calibration is not None and self.match_threshold != self.calibration.match_threshold:
            import dataclasses

            self.calibration = dataclasses.replace(self.calibration, match_threshold=self.match_threshold)
        model, _ = load_bevnet(st.weights)
        self._setup(model)

    @classmethod
    def from_model(cls, model, no_match: str = "null", calibration=None):
        """An estimator around an in-memory BevNet (tests): no checkpoint file; ``calibration`` a
        :class:`~slicecli.estimators.match.MatchCalibration` or None."""
        self = cls.__new__(cls)
        self.no_match, self.calibration = no_match, calibration
        self.match_threshold = calibration.match_threshold if calibration is not None else 0.5
        self._setup(model.eval())
        return self

    def _setup(self, model):
        self.model = model
        self.bev_conf = model.conf.bev_conf()
        self.scale = float(model.logit_scale().detach())
        self.no_match_logit = float(model.no_match_logit().detach())
        self.init_search(self.bev_conf, LearnedFeatures(model), self.scale)

    def poses(self, item, r):
        """bev's poses with the no-match probability (module doc)."""
        from slicecli.learned.bevnet.model import no_match_probability
        from slicecli.learned.negatives import null_points

        n = len(r["x"])
        z = np.asarray(r["lse"], dtype=np.float64) - self.no_match_logit
        peak = np.asarray(r["peak"], dtype=np.float64)
        if self.calibration is None:
            p = no_match_probability(r["lse"], self.no_match_logit).numpy()
            drawn = p >= self.match_threshold
        else:
            score = self.calibration.p_match(z, peak)
            p = 1.0 - score
            drawn = self.calibration.replaced(z, peak)
        if self.no_match != "null":
            drawn = np.zeros(n, dtype=bool)
        cam = np.stack([r["x"], r["y"]], axis=1)
        raw = cam + r["centroid"]
        pts = np.where(drawn[:, None], null_points(item.query_id, item.ref_id, n, item.tile.shape[0]), raw)
        return SlicePoses(pts, r["heading"], 1.0 - p if self.calibration is None else score,
                          {"camera": cam, "ncc": r["score"], "p_no_match": p, "no_match": drawn,
                           "raw_xy": raw, "match_logit": z, "match_peak": peak})
