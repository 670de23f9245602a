"""``--estimator ccvpe``: per-slice poses from a trained :class:`~slicecli.learned.ccvpe.model.CCVPENet`.

Per pair: cut the ``n`` slices at the net's slice size, rotate the tile once per slice to the
reference direction (see :mod:`slicecli.learned.ccvpe.data` for the frame), run all ``n`` slices in
one forward pass (several pairs at once with :meth:`CCVPEEstimator.run_batch`), read the
heatmap argmax and the orientation there, and map them back: scene point ``(x, y)`` in the
original tile (px), camera heading of slice ``i`` = its viewing azimuth - ``360 i / n`` (deg),
score = the softmax peak. GPU when ``torch.cuda.is_available()`` (or ``device=...``).

Single-shot (the learned baseline, CCVPE proper): ``single_weights`` names a whole-panorama
network (``ground = panorama``, trained with ``slicecli train slice --config tiny-pano``); it
sees the panorama resized to ``s x 2s`` and the tile rotated once (the reference rotation of a
one-slice cut) and gives one camera pose, score = its softmax peak. Without it the estimator
has no single-shot pose.

Settings (``--estimator-set KEY=VALUE``): ``weights`` (checkpoint path, required), ``config``
(``tiny``/``paper``: only for plain state_dicts without a config), ``single_weights`` (the
whole-panorama checkpoint, optional), ``device`` (auto|cpu|cuda...), ``threads`` (CPU threads,
default: torch's), ``precision`` (``float32``, the default, or ``float64``: slower, but the
numbers no longer depend on which convolution kernels the CPU's library picks for a batch size),
``no_match`` and ``match_threshold`` (a net with the no-match bin, config ``tiny-match``),
``mode`` (``eager``, the default: the torch forward; ``onnx``: the same forward exported once to
ONNX and run by ONNX Runtime on the CPU in float32, both networks, cached next to each
checkpoint under its digest or in ``export_dir``, as the slice-loc estimator's ``mode=onnx``:
:mod:`slicecli.learned.onnxrt`; equal to ``eager`` up to float rounding).

**No match.** A ``tiny-match`` net also says, per slice, how likely its location is not in
this tile (``p``, the extra softmax bin). With ``no_match = null`` (the default) a slice with
``p >= match_threshold`` (0.5) carries no evidence, and gets what the a-contrario test assumes
of such a slice: its scene point is drawn uniformly in the tile (RNG seeded by the query and
reference ids, so a run is reproducible; the heading stays the net's). Its geometric error is
then a draw from the background, so the NFA counts it against the pair instead of the net's
argmax on a tile that does not hold the place. ``no_match = keep``: the argmax regardless.
The score of a ``tiny-match`` slice is ``1 - p`` (else the softmax peak); ``extra`` holds ``p``
as ``p_no_match`` and which slices were drawn (``no_match``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.estimators.base import Estimator, SingleShot, SlicePoses
from slicecli.learned.negatives import null_points
from slicecli.learned.runtime import runtime_settings


@dataclass
class CCVPESettings:
    """``--estimator-set`` keys of the ccvpe estimator (module doc)."""

    weights: str | None = None
    config: str | None = None
    single_weights: str | None = None
    device: str | None = None
    threads: int | None = None
    precision: str | None = None
    no_match: str = "null"  # null | keep (module doc)
    match_threshold: float = 0.5
    mode: str = "eager"  # eager | onnx (module doc)
    export_dir: str | None = None


ONNX_GRAPH = "ccvpe-forward"  # the exported graph's name in its cache file (onnxrt.export_path)


class OnnxCCVPE:
    """A :class:`CCVPENet`'s forward run by ONNX Runtime on its exported
    :class:`~slicecli.learned.ccvpe.model.CCVPEGraph`: ``(slices, tiles)`` -> the outputs dict
    :func:`decode` reads; ``conf`` the net's config."""

    def __init__(self, graph, conf, outputs):
        self.graph, self.conf, self.outputs = graph, conf, outputs

    def __call__(self, slices, tiles):
        return dict(zip(self.outputs, self.graph(slices, tiles)))

    def parameters(self):
        return iter(())  # no torch weights: predict_slices feeds float32


def onnx_ccvpe(weights, model, export_dir=None, threads=None) -> OnnxCCVPE:
    """``model`` (loaded from ``weights``) as :class:`OnnxCCVPE`, exported unless cached."""
    from slicecli.learned.ccvpe.model import CCVPEGraph
    from slicecli.learned.onnxrt import graph_for

    graph = CCVPEGraph(model.float().eval())

    def build():
        return graph, graph.example(), graph.inputs, graph.outputs, graph.dynamic_axes

    return OnnxCCVPE(graph_for(weights, ONNX_GRAPH, build, export_dir, threads), model.conf, graph.outputs)


def predict_slices(model, slices, tiles, device="cpu", no_match: bool = False):
    """Run the net. slices (B, s, s, 3), tiles (B, T, T, 3) uint8 BGR -> ``xy (B, 2)`` output px,
    ``azimuth (B,)`` deg (rotated frame), ``score (B,)`` and with ``no_match`` also ``p_no_match
    (B,)`` (:func:`~slicecli.learned.ccvpe.model.no_match_probability`); numpy float64. Inputs
    take the dtype of the model's parameters (float64 models run in float64)."""
    import torch

    from slicecli.learned.ccvpe.data import image_tensor
    from slicecli.learned.ccvpe.model import decode, no_match_probability

    p0 = next(model.parameters(), None)  # stand-in models in tests have none
    dtype = torch.float32 if p0 is None else p0.dtype
    with torch.no_grad():
        out = model(image_tensor(slices).to(device, dtype), image_tensor(tiles).to(device, dtype))
        xy, az, score = decode(out)
        res = [xy, az, score] + ([no_match_probability(out)] if no_match else [])
    return tuple(t.cpu().double().numpy() for t in res)


def restore(xy_out, azimuth, angles, n: int, S: int, net):
    """Output-frame predictions of the ``n`` slices of one pair -> original tile frame.

    xy_out (n, 2) output px, azimuth (n,) deg (rotated frame), angles (n,) the reference
    rotations (deg). Returns ``xy (n, 2)`` tile px and per-slice camera headings ``(n,)`` deg.
    """
    from slicecli.learned.ccvpe.data import from_net
    from slicecli.slicing import restore_points

    rot = from_net(xy_out, S, net.out_size)  # output px -> rotated-tile px (S frame)
    xy = np.stack([restore_points(rot[i], angles[i], S) for i in range(n)])
    heading = (np.asarray(azimuth) - np.asarray(angles) - 360.0 * np.arange(n) / n) % 360.0
    return xy, heading


class CCVPEEstimator(Estimator):
    """The CCVPE family as a slice-pose estimator (module doc)."""

    name = "ccvpe"
    needs_images = True
    batched = True

    @classmethod
    def pairs_per_call(cls, conf):
        """8 pairs per forward pass on a GPU; 1 on the CPU, where the convolutions are
        compute-bound and batching measured no gain (benchmarks/bench_learned.py)."""
        from slicecli.learned.runtime import resolve_device

        return 8 if resolve_device((conf or {}).get("device")).startswith("cuda") else 1

    def __init__(self, conf=None):
        from slicecli.config import check_keys
        from slicecli.learned.ccvpe.model import load_ccvpe

        d = check_keys(CCVPESettings, conf, "ccvpe estimator")
        if not d.get("weights"):
            raise SlicecliError("the ccvpe estimator needs --estimator-set weights=W.pt")
        self.mode = str(d.get("mode", "eager"))
        if self.mode not in ("eager", "onnx"):
            raise SlicecliError(f"ccvpe mode must be eager or onnx, got {self.mode!r}")
        if self.mode == "onnx":
            from slicecli.learned.onnxrt import onnx_settings

            d = onnx_settings(d, "ccvpe")
        self.device, dtype = runtime_settings(d, "ccvpe")
        self.no_match = d.get("no_match", "null")
        self.match_threshold = float(d.get("match_threshold", 0.5))
        if self.no_match not in ("null", "keep"):
            raise SlicecliError(f"ccvpe estimator: no_match must be null or keep, got {self.no_match!r}")
        self.model, ckpt = load_ccvpe(d["weights"], d.get("config"), map_location="cpu")
        if self.model.conf.ground != "slice":
            raise SlicecliError("weights= is a whole-panorama network; give it as single_weights= and a slice "
                                "network as weights=", path=d["weights"])
        self.model.to(self.device, dtype)
        self.net = self.model.conf
        self.weights = str(d["weights"])
        self.metrics = ckpt.get("metrics", {}) if isinstance(ckpt, dict) else {}
        self.single = None
        if d.get("single_weights"):
            self.single, _ = load_ccvpe(d["single_weights"], None, map_location="cpu")
            if self.single.conf.ground != "panorama":
                raise SlicecliError("single_weights= must be a whole-panorama network (ground = panorama), "
                                    "this one is a slice network", path=d["single_weights"])
            self.single.to(self.device, dtype)
        if self.mode == "onnx":
            self.model = onnx_ccvpe(d["weights"], self.model, d.get("export_dir"), d.get("threads"))
            if self.single is not None:
                self.single = onnx_ccvpe(d["single_weights"], self.single, d.get("export_dir"), d.get("threads"))

    @classmethod
    def from_model(cls, model, device: str = "cpu", single=None):
        """An estimator around in-memory models (tests, notebooks): no checkpoint file."""
        self = cls.__new__(cls)
        self.model, self.net, self.device, self.mode = model, model.conf, device, "eager"
        self.weights, self.metrics, self.single = None, {}, single
        self.no_match, self.match_threshold = "null", 0.5
        return self

    def _inputs(self, item):
        from slicecli.learned.ccvpe.data import rotated_tiles
        from slicecli.slicing import make_slices, reference_rotation_deg

        if item.pano is None or item.tile is None:
            raise SlicecliError("the ccvpe estimator needs the panorama and the tile", query=item.query_id)
        sc = replace(item.slicing, size=self.net.slice_size)
        slices = make_slices(item.pano, sc)
        angles = np.array([reference_rotation_deg(i, sc.n, item.prior_heading) for i in range(sc.n)])
        return slices, rotated_tiles(item.tile, angles, self.net.tile_size), angles

    def run_batch(self, items):
        """Several pairs in one forward pass: list of PairInput -> list of SlicePoses."""
        prepared = [self._inputs(it) for it in items]
        if not prepared:
            return []
        xy, az, score, p_nm = predict_slices(self.model, np.concatenate([p[0] for p in prepared]),
                                             np.concatenate([p[1] for p in prepared]), self.device, no_match=True)
        nm_net = bool(getattr(self.net, "no_match", False))
        out, k = [], 0
        for it, (sl, _, angles) in zip(items, prepared):
            n, S = len(sl), it.tile.shape[0]
            pts, hd = restore(xy[k:k + n], az[k:k + n], angles, n, S, self.net)
            extra = {"rotated_xy": xy[k:k + n], "angles": angles}
            sc = score[k:k + n]
            if nm_net:
                p = p_nm[k:k + n]
                drawn = p >= self.match_threshold if self.no_match == "null" else np.zeros(n, dtype=bool)
                pts = np.where(drawn[:, None], null_points(it.query_id, it.ref_id, n, S), pts)
                sc = 1.0 - p
                extra.update(p_no_match=p, no_match=drawn)
            out.append(SlicePoses(pts, hd, sc, extra))
            k += n
        return out

    def single_shots(self, items):
        """Whole-panorama poses of several pairs in one forward pass -> list of SingleShot."""
        from slicecli.learned.ccvpe.data import panorama_inputs

        net = self.single.conf
        prepared = [panorama_inputs(it.pano, it.tile, it.prior_heading, net) for it in items]
        xy, az, score = predict_slices(self.single, np.concatenate([p[0] for p in prepared]),
                                       np.concatenate([p[1] for p in prepared]), self.device)
        out = []
        for k, (it, (_, _, angles)) in enumerate(zip(items, prepared)):
            pts, hd = restore(xy[k:k + 1], az[k:k + 1], angles, 1, it.tile.shape[0], net)
            out.append(SingleShot(float(pts[0, 0]), float(pts[0, 1]), float(hd[0]), float(score[k])))
        return out

    def run_many(self, items, single_shot: bool = True):
        """list of PairInput -> list of (SlicePoses, SingleShot or None); batched across pairs."""
        poses = self.run_batch(items)
        ss = self.single_shots(items) if single_shot and self.single is not None and items else [None] * len(items)
        return list(zip(poses, ss))

    def run(self, item, single_shot: bool = True):
        """(SlicePoses, SingleShot or None): the single-shot pose needs ``single_weights``."""
        return self.run_many([item], single_shot)[0]
