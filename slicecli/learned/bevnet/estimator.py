"""``--estimator bev-net``: bev's search on learned features (:class:`~slicecli.learned.bevnet.model.BevNet`).

Per pair exactly the ``bev`` estimator's path (:class:`slicecli.estimators.bev.BevMatcher`: the
slices' flat-ground BEVs, every camera cell and the heading grid by FFT correlation, heading
halvings and the sub-cell parabola; the scene point = camera + the footprint centroid turned to
the heading), on one grid of the checkpoint's ``res_m`` (coarse = fine level), with the
network's features instead of Lab (:class:`LearnedFeatures`). The layout is not consulted
(metres per pixel and camera height come with the pair), so it runs on DReSS-D as on VIGOR.

**No match.** Per slice ``p = p(no match)`` from the log-sum-exp of the scaled coarse scores over
every searched heading and cell and the learned no-match logit, the softmax it was trained with
(:func:`~slicecli.learned.bevnet.model.no_match_probability`). With ``no_match = null`` (the
default) a slice with ``p >= match_threshold`` (0.5) gets a scene point drawn uniformly in the
tile (:func:`slicecli.learned.negatives.null_points`: what the NFA's background model assumes
of a slice without evidence; heading kept); ``keep``: the argmax regardless. Score: ``1 - p``;
``extra`` holds ``camera``, ``ncc`` (bev's fine-level score), ``p_no_match`` and ``no_match``.

Settings (``--estimator-set``): ``weights`` (required), ``threads``, ``no_match``, ``match_threshold``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.estimators.base import Estimator, SingleShot, SlicePoses


@dataclass
class BevNetSettings:
    """``--estimator-set`` keys of the bev-net estimator (module doc)."""

    weights: str | None = None
    threads: int | None = None
    no_match: str = "null"  # null | keep
    match_threshold: float = 0.5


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


class BevNetEstimator(Estimator):
    """The bev-net family as a slice-pose estimator (module doc)."""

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
        self.no_match, self.match_threshold = st.no_match, float(st.match_threshold)
        if not 0.0 < self.match_threshold <= 1.0:  # nan too: 0 would draw every slice's point
            raise SlicecliError(f"bev-net estimator: match_threshold must be in (0, 1], got {st.match_threshold!r}")
        if self.no_match not in ("null", "keep"):
            raise SlicecliError(f"bev-net estimator: no_match must be null or keep, got {self.no_match!r}")
        model, _ = load_bevnet(st.weights)
        self._setup(model)

    @classmethod
    def from_model(cls, model, no_match: str = "null"):
        """An estimator around an in-memory BevNet (tests): no checkpoint file."""
        self = cls.__new__(cls)
        self.no_match, self.match_threshold = no_match, 0.5
        self._setup(model.eval())
        return self

    def _setup(self, model):
        self.model = model
        self.features = LearnedFeatures(model)
        self.bev_conf = model.conf.bev_conf()
        self.scale = float(model.logit_scale().detach())
        self.no_match_logit = float(model.no_match_logit().detach())
        self._matchers = {}

    def _matcher(self, item):
        from slicecli.estimators.bev import BevMatcher

        key = (item.meters_per_pixel, item.cam_height_m)
        if key not in self._matchers:
            self._matchers[key] = BevMatcher(self.bev_conf, *key, features=self.features)
        return self._matchers[key]

    def run(self, item, single_shot: bool = True):
        from slicecli.learned.bevnet.model import no_match_probability
        from slicecli.learned.negatives import null_points
        from slicecli.slicing import make_slices

        if item.pano is None or item.tile is None:
            raise SlicecliError("the bev-net estimator needs the panorama and the tile", query=item.query_id)
        m = self._matcher(item)
        tf = m.tile_features(item.tile)
        sc = replace(item.slicing, size=self.bev_conf.slice_size)
        tm = m.slice_templates(make_slices(item.pano, sc), sc.hfov, sc.vfov, sc.pitch)
        offs = 360.0 * np.arange(sc.n) / sc.n
        r = m.match(tf, tm, offs, item.prior_heading, item.window_deg, logit_scale=self.scale)
        p = no_match_probability(r["lse"], self.no_match_logit).numpy()
        cam = np.stack([r["x"], r["y"]], axis=1)
        pts = cam + r["centroid"]
        drawn = p >= self.match_threshold if self.no_match == "null" else np.zeros(sc.n, dtype=bool)
        pts = np.where(drawn[:, None], null_points(item.query_id, item.ref_id, sc.n, item.tile.shape[0]), pts)
        poses = SlicePoses(pts, r["heading"], 1.0 - p, {"camera": cam, "ncc": r["score"], "p_no_match": p,
                                                         "no_match": drawn})
        ss = None
        if single_shot:
            s = m.match(tf, m.pano_template(item.pano), np.zeros(1), item.prior_heading, item.window_deg)
            ss = SingleShot(float(s["x"][0]), float(s["y"][0]), float(s["heading"][0]), float(s["score"][0]))
        return poses, ss
