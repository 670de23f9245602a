"""``--estimator slice-loc``: the public Slice-Loc inference pipeline around :class:`SliceLocNet`.

Per pair (facts of the public datasets.py / Sliced_Pose_Estimation.py, SPEC 5.6):

1. the ``n`` slices of the ``slice-loc`` preset and, per slice, the tile as the public
   ``SkyMapLocation`` prepares it (:func:`slicecli.learned.sliceloc.data.pair_inputs`), RGB,
   ImageNet-normalised;
2. one forward pass for the ``n`` slices (several pairs per pass with ``--batch``), the public
   read-out (:func:`slicecli.learned.sliceloc.model.read_out`: heatmap argmax as (col, row), the
   orientation field there) -> the public ``(n, 4)`` Pose3DoF array;
3. :func:`slicecli.interop.slice_loc_poses`, the same conversion as ``import-poses``: tile px, this
   project's slice order and heading.

Settings (``--estimator-set KEY=VALUE``): ``weights`` (checkpoint, required), ``device``
(auto|cpu|cuda...), ``threads`` (CPU threads), ``precision`` (float32 | float64 | bf16: bfloat16
autocast, refused on hardware without bf16 units), ``crop`` (px of the tile the network sees:
``auto`` = 640 as the public code, or the whole tile when it is smaller than that; a number;
``tile`` = the whole tile), ``mode``:

* ``fast`` (default): the same numbers as ``eager`` up to float rounding, at ~1/3 of its
  arithmetic: the orientation decoder runs on the receptive field of the heatmap's peak only
  (:meth:`SliceLocNet.locate`; the read-out reads nothing else of the field), on an
  :func:`~slicecli.learned.sliceloc.model.inference_copy` of the net (batch norms folded into
  the convs, the squeeze-excitations' 1 x 1 convs as matrix products);
* ``onnx``: ``fast``'s computation (the same inference copy and :meth:`SliceLocNet.locate`)
  exported once to ONNX and run by ONNX Runtime (:mod:`slicecli.learned.onnxrt`; CPU, float32;
  needs ``pip install 'slicecli[onnx]'``, refused in one line without it). The export is cached
  as ``<weights stem>.<weights digest>.<graph tag>.onnx`` next to the weights, or in
  ``export_dir``; a changed checkpoint exports anew. Equal to ``eager`` up to float rounding;
* ``eager``: the public forward as written (the whole orientation field), then the read-out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.estimators.base import Estimator, SlicePoses
from slicecli.learned.runtime import autocast, imagenet_tensor, runtime_settings
from slicecli.learned.sliceloc.data import PUBLIC_CROP


@dataclass
class SliceLocSettings:
    """``--estimator-set`` keys of the slice-loc estimator (module doc)."""

    weights: str | None = None
    device: str | None = None
    threads: int | None = None
    precision: str | None = None
    crop: str = "auto"
    mode: str = "fast"
    export_dir: str | None = None


MODES = ("fast", "eager", "onnx")
ONNX_GRAPH = "sliceloc-locate"  # the exported graph's name in its cache file (onnxrt.export_path)
ONNX_GROUND, ONNX_ENCODED = "sliceloc-ground", "sliceloc-encoded"  # mode=onnx's two (the grouped path)


def predict(net, slices, tiles, device="cpu", mode="eager", precision=None):
    """Forward + public read-out. slices, tiles (B, 512, 512, 3) uint8 RGB -> (B, 4) float64
    ``x, y, cos, sin`` (512-frame px) and the softmax peak (B,). mode ``fast`` / ``onnx``:
    ``net`` has :meth:`SliceLocNet.locate` (an :func:`inference_copy`, or :class:`OnnxLocator`),
    else its forward runs (module doc)."""
    import torch

    from slicecli.learned.sliceloc.model import read_out, read_out_at

    p0 = next(net.parameters(), None)
    dtype = torch.float32 if p0 is None else p0.dtype
    grd, sat = imagenet_tensor(slices, dtype).to(device), imagenet_tensor(tiles, dtype).to(device)
    with torch.inference_mode(), autocast(device, precision):
        if mode in ("fast", "onnx"):
            heatmap, rows, cols, ori = net.locate(grd, sat)
            arr = read_out_at(rows, cols, ori)
        else:
            _, heatmap, ori = net(grd, sat)[:3]
            arr = read_out(heatmap, ori)
        return arr, heatmap.flatten(1).amax(dim=1).double().cpu().numpy()


def ground_codes(net, slices, device="cpu", precision=None):
    """mode ``fast``: the ground encoder (:meth:`SliceLocNet.encode_ground`) of one query's
    slices (n, 512, 512, 3) uint8 RGB -> its six descriptors, made once for all its candidates."""
    import torch

    p0 = next(net.parameters(), None)
    dtype = torch.float32 if p0 is None else p0.dtype
    with torch.inference_mode(), autocast(device, precision):
        return net.encode_ground(imagenet_tensor(slices, dtype).to(device))


def predict_encoded(net, codes, tiles, device="cpu", precision=None):
    """mode ``fast``'s :func:`predict` from ground codes: ``codes`` (per pair, its query's
    :func:`ground_codes`), ``tiles`` (per pair, (n, 512, 512, 3) uint8 RGB) -> per pair ``(arr (n,
    4), peak (n,))``, one forward pass (:meth:`SliceLocNet.locate_encoded`). The numbers of
    :func:`predict` when the ground encoder saw the same batch."""
    import torch

    from slicecli.learned.sliceloc.model import read_out_at

    p0 = next(net.parameters(), None)
    dtype = torch.float32 if p0 is None else p0.dtype
    sizes = [len(t) for t in tiles]
    with torch.inference_mode(), autocast(device, precision):
        g = [torch.cat(parts) for parts in zip(*codes)]
        heatmap, rows, cols, ori = net.locate_encoded(g, imagenet_tensor(np.concatenate(tiles), dtype).to(device))
        arr, peak = read_out_at(rows, cols, ori), heatmap.flatten(1).amax(dim=1).double().cpu().numpy()
    ends = np.cumsum(sizes)
    return [(arr[e - n:e], peak[e - n:e]) for e, n in zip(ends, sizes)]


class OnnxLocator:
    """:meth:`SliceLocNet.locate` run by ONNX Runtime on the exported :class:`LocateGraph`:
    ``locate(grd, sat)`` -> ``(heatmap, rows, cols, ori)`` CPU tensors, as the torch method."""

    def __init__(self, graph):
        self.graph = graph

    def locate(self, grd, sat):
        return self.graph(grd, sat)

    def parameters(self):
        return iter(())  # no torch weights: predict feeds float32


class OnnxSplitLocator:
    """The grouped path's two halves run by ONNX Runtime (``mode=onnx``): the exported
    :class:`~slicecli.learned.sliceloc.model.GroundGraph` and
    :class:`~slicecli.learned.sliceloc.model.EncodedGraph`, called as the torch methods
    ``encode_ground(grd)`` and ``locate_encoded(g, sat)`` (CPU tensors)."""

    def __init__(self, ground, encoded):
        self.ground, self.encoded = ground, encoded

    def encode_ground(self, grd):
        return list(self.ground(grd))

    def locate_encoded(self, g, sat):
        return self.encoded(*g, sat)

    def locate(self, grd, sat):
        return self.locate_encoded(self.encode_ground(grd), sat)

    def parameters(self):
        return iter(())  # no torch weights: predict feeds float32


class SliceLocEstimator(Estimator):
    """The published Slice-Loc model as a slice-pose estimator (module doc)."""

    name = "slice-loc"
    needs_images = True
    batched = True
    groups_by_query = True

    @classmethod
    def pairs_per_call(cls, conf):
        """8 pairs per forward pass on a GPU; 1 on the CPU, where the convolutions are
        compute-bound and batching measured no gain (benchmarks/bench_learned.py)."""
        from slicecli.learned.runtime import resolve_device

        return 8 if resolve_device((conf or {}).get("device")).startswith("cuda") else 1

    def __init__(self, conf=None):
        from slicecli.config import check_keys
        from slicecli.learned.sliceloc.model import load_sliceloc

        d = check_keys(SliceLocSettings, conf, "slice-loc estimator")
        if not d.get("weights"):
            raise SlicecliError("the slice-loc estimator needs --estimator-set weights=model.pt "
                                "(a released Slice-Loc checkpoint or one from slicecli train slice --config slice-loc)")
        self.mode = str(d.get("mode", "fast"))
        if self.mode not in MODES:
            raise SlicecliError(f"slice-loc mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.mode == "onnx":
            from slicecli.learned.onnxrt import onnx_settings

            d = onnx_settings(d, "slice-loc")
        self.device, dtype = runtime_settings(d, "slice-loc", bf16=True)
        self.pass_pairs = self.pairs_per_call({"device": self.device})
        self.precision = d.get("precision")
        self.crop = self._crop_setting(d.get("crop", "auto"))
        self.weights = str(d["weights"])
        if self.mode == "onnx":
            self.net, self.runner = None, self._onnx_runner(d.get("export_dir"), d.get("threads"))
            return
        self.net = load_sliceloc(self.weights, device=self.device).to(dtype)
        self.runner = self._runner()

    def _runner(self):
        """The module predict runs: the net itself (eager) or its inference copy (fast)."""
        from slicecli.learned.sliceloc.model import inference_copy

        return self.net if self.mode == "eager" else inference_copy(self.net)

    def _onnx_runner(self, export_dir, threads):
        """mode=onnx: the cached exports of the weights' inference copy, its ground encoder and
        the rest (:class:`OnnxSplitLocator`; exported now when there are none: the checkpoint
        loads only then)."""
        from slicecli.learned.onnxrt import graph_for
        from slicecli.learned.sliceloc.model import EncodedGraph, GroundGraph, inference_copy, load_sliceloc

        net = []

        def build(cls):
            def make():
                if not net:
                    net.append(inference_copy(load_sliceloc(self.weights, device="cpu").float()))
                graph = cls(net[0])
                return graph, graph.example(), graph.inputs, graph.outputs, graph.dynamic_axes

            return make

        return OnnxSplitLocator(graph_for(self.weights, ONNX_GROUND, build(GroundGraph), export_dir, threads),
                                graph_for(self.weights, ONNX_ENCODED, build(EncodedGraph), export_dir, threads))

    @staticmethod
    def _crop_setting(v):
        v = str(v).strip().lower()
        if v in ("auto", "tile"):
            return v
        try:
            c = int(float(v))
        except ValueError:
            c = 0
        if c < 8:
            raise SlicecliError(f"slice-loc crop must be auto, tile or a size in px >= 8, got {v!r}")
        return c

    def crop_for(self, tile_size: int) -> int:
        if self.crop == "tile" or (self.crop == "auto" and tile_size < PUBLIC_CROP):
            return int(tile_size)
        return PUBLIC_CROP if self.crop == "auto" else int(self.crop)

    @classmethod
    def from_net(cls, net, device: str = "cpu", crop="auto", mode="eager"):
        """An estimator around an in-memory network (tests, notebooks, training's validation):
        no checkpoint file. mode ``eager`` takes any module with the forward's outputs
        (stand-ins); ``fast`` needs a :class:`SliceLocNet`."""
        self = cls.__new__(cls)
        self.net, self.device, self.weights, self.crop = net, device, None, cls._crop_setting(crop)
        self.pass_pairs = cls.pairs_per_call({"device": device})
        if mode == "onnx":
            raise SlicecliError("slice-loc mode=onnx needs a checkpoint file (the export is keyed by its digest)")
        self.mode = mode
        self.precision = None
        self.runner = self._runner()
        return self

    def run_many(self, items, single_shot: bool = True):
        """list of PairInput -> list of (SlicePoses, None), in order; the public model has no
        whole-panorama (single-shot) pose. The pairs of one query (the same panorama bytes,
        slicing and prior) share its slices and, in mode ``fast``, its ground encoding
        (:func:`ground_codes`: once per query); the rest runs in forward passes of at most
        ``pass_pairs`` pairs (the device's :meth:`pairs_per_call`: 8 on a GPU, 1 on the CPU), the
        chunk's pairs in their order."""
        from dataclasses import replace

        from slicecli.cache import digest
        from slicecli.learned.sliceloc.data import SLICING, prepare_tile
        from slicecli.slicing import make_slices

        queries, of, encoded = {}, [], self.mode in ("fast", "onnx")
        for it in items:
            if it.pano is None or it.tile is None:
                raise SlicecliError("the slice-loc estimator needs the panorama and the tile", query=it.query_id)
            key = (digest(it.pano), it.slicing.n, it.prior_heading)
            if key not in queries:  # fast: only the codes are kept (12 slices at 512 px are 9 MB)
                slices = make_slices(it.pano, replace(SLICING, n=it.slicing.n))[..., ::-1]  # RGB, as pair_inputs
                queries[key] = ground_codes(self.runner, slices, self.device, self.precision) if encoded else slices
            of.append(queries[key])
        res = []
        for j in range(0, len(items), self.pass_pairs):
            part = items[j:j + self.pass_pairs]
            tiles = [np.stack([prepare_tile(it.tile, s, it.slicing.n, it.prior_heading, (0.0, 0.0),
                                            self.crop_for(it.tile.shape[0])) for s in range(it.slicing.n)])
                     for it in part]
            q = of[j:j + self.pass_pairs]
            if encoded:
                res += predict_encoded(self.runner, q, tiles, self.device, self.precision)
                continue
            arr, peak = predict(self.runner, np.concatenate(q), np.concatenate(tiles), self.device, self.mode,
                                self.precision)
            ends = np.cumsum([len(t) for t in tiles])
            res += [(arr[e - len(t):e], peak[e - len(t):e]) for e, t in zip(ends, tiles)]
        return [self._poses(it, *r) for it, r in zip(items, res)]

    def _poses(self, it, a, peak):
        from slicecli.interop import slice_loc_poses

        n, S = it.slicing.n, it.tile.shape[0]
        xy, heading = slice_loc_poses(a, 512.0, S, self.crop_for(S), it.prior_heading)
        order = (np.arange(n) + n // 2) % n  # the same relabelling as the poses
        return SlicePoses(xy, heading, peak[order], {"pose3dof": a}), None

    def run(self, item, single_shot: bool = True):
        return self.run_many([item], single_shot)[0]
