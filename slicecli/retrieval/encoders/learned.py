"""The ``learned`` encoder: a checkpoint of ``slicecli train retrieval`` (the network of
:mod:`slicecli.retrieval.net`; needs torch only)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.formats import file_digest
from slicecli.learned.runtime import imagenet_tensor, resolve_device
from slicecli.retrieval.encoders.base import Encoder, l2_normalise
from slicecli.retrieval.imageio import progress_bar, read_rgb, resize_rgb


@dataclass
class LearnedSettings:
    """The ``--encoder-opt`` settings of :class:`LearnedEncoder`: ``device`` cpu | cuda[:N] |
    auto; ``batch_size`` images per forward pass; ``threads`` torch CPU threads (None: torch's);
    ``mode`` eager (torch) | onnx (each view's network exported once to ONNX, cached next to
    the checkpoint under its digest or in ``export_dir``, and run by ONNX Runtime on the CPU in
    float32: :mod:`slicecli.learned.onnxrt`; the same embeddings up to float rounding);
    ``tta`` more looks at each image, ``+``-joined names of :data:`TTA_VIEWS` ("" = none):
    ``flip`` mirrored (the trainer's flip pair: panorama columns u -> W-1-u, tile x -> T-1-x,
    azimuth a -> -a in both), ``rot180`` turned half round (the trainer's rot90 pair with k = 2:
    tile rotated 180 deg, panorama rolled by W/2 columns), likewise ``rot90``, ``rot270`` and
    ``flip-rot90`` ... (mirrored, then turned), ``d4`` all seven; ``feature_rolls`` (1, 2 or 4)
    each look's final feature map also rolled by 1 / rolls of a turn before the head
    (:meth:`~slicecli.retrieval.net.RetrievalNet.rolled`: more looks for the price of a head).
    The embedding is the V unit vectors (the plain one first, then the views in
    :data:`TTA_VIEWS` order; within a view its rolls in order) side by side over sqrt(V): a
    pair's score is the mean of its V cosines, at 1 + len(tta) network passes
    (docs/retrieval_training.md)."""

    device: str = "cpu"
    batch_size: int = 64
    threads: int | None = None
    mode: str = "eager"
    export_dir: str | None = None
    tta: str = ""
    feature_rolls: int = 1


def _view(k: int, flip: bool) -> dict:
    """The trainer's pair transform (retrieval.train.augment_pair) as a test-time view: mirrored
    first if ``flip`` (panorama columns u -> W-1-u, tile x -> T-1-x), then turned by k * 90 deg
    clockwise (tile ``rot90(k=-k)``, panorama rolled right by k * W/4 columns). Each map takes an
    array and its row and column axes (``h``, ``w``): (H, W, 3) images (0, 1) or (B, H, W, C)
    batches (1, 2), whose pixels it only moves."""
    def pano(a, h=0, w=1):
        if k % 2 and a.shape[w] % 4:  # a quarter turn must be a whole number of columns, as in training
            raise SlicecliError(f"learned encoder: tta rot90 / rot270 need a panorama width divisible by 4, "
                                f"got {a.shape[w]}")
        a = np.flip(a, axis=w) if flip else a
        return np.roll(a, k * a.shape[w] // 4, axis=w) if k else a

    def tile(a, h=0, w=1):
        a = np.flip(a, axis=w) if flip else a
        return np.rot90(a, k=-k, axes=(h, w)) if k else a

    return {"pano": pano, "tile": tile}


#: The test-time views ``tta`` may name, in the order their embeddings follow the plain one:
#: for each network view (``pano``, ``tile``) the map of an (H, W, 3) image that the trainer's
#: pair transform applies to it: the seven other elements of the square's symmetry group
#: (flip, rotations by 90, 180, 270 deg, and a mirror followed by each rotation). ``flip`` and
#: ``rot180`` come first, so the embeddings of ``tta=flip+rot180`` keep their layout.
TTA_VIEWS = {
    "flip": _view(0, True),
    "rot180": _view(2, False),
    "rot90": _view(1, False),
    "rot270": _view(3, False),
    "flip-rot90": _view(1, True),
    "flip-rot180": _view(2, True),
    "flip-rot270": _view(3, True),
}

#: ``tta = "d4"``: every view of :data:`TTA_VIEWS` (eight looks at each image).
TTA_ALL = "d4"


def tta_views(tta) -> tuple:
    """``tta`` ("flip+rot180", "flip", "d4", "") -> the view names in :data:`TTA_VIEWS` order; an
    unknown or repeated name is a one-line error."""
    if not isinstance(tta, str):
        raise SlicecliError(f"learned encoder: tta must be text such as 'flip' or 'flip+rot180', got {tta!r}")
    names = list(TTA_VIEWS) if tta.strip() == TTA_ALL else [n.strip() for n in tta.split("+") if n.strip()]
    bad = [n for n in names if n not in TTA_VIEWS]
    if bad or len(set(names)) != len(names):
        raise SlicecliError(f"learned encoder: tta {tta!r}: views are {', '.join(TTA_VIEWS)}, each at most once"
                            f" (or {TTA_ALL!r}: all of them)")
    return tuple(n for n in TTA_VIEWS if n in names)


class LearnedEncoder(Encoder):
    """A retrieval encoder trained by ``slicecli train retrieval`` (one backbone for both views,
    :mod:`slicecli.retrieval.net`).

    Panoramas are resized to the checkpoint's ``pano_size`` (H x W), tiles to ``tile_size``
    squared, by the same resize the trainer used; batches of ``batch_size`` images; rows are
    L2-normalised, (N, dim) float32. Loading is strict (a wrong file is a one-line error listing
    missing / unexpected / mismatched keys); DDP ``module.`` prefixes are accepted. The
    fingerprint holds the SHA-256 of the whole checkpoint file, so an index built with any
    other weights is refused.
    """

    name = "learned"

    def __init__(self, weights, *, device: str = LearnedSettings.device, batch_size: int = LearnedSettings.batch_size,
                 threads: int | None = LearnedSettings.threads, mode: str = LearnedSettings.mode,
                 export_dir: str | None = LearnedSettings.export_dir, tta: str = LearnedSettings.tta,
                 feature_rolls: int = LearnedSettings.feature_rolls):
        if weights is None:
            raise SlicecliError("encoder 'learned' needs --weights W.pt (a checkpoint of slicecli train retrieval)")
        self.path = Path(weights)
        if not self.path.is_file():
            raise SlicecliError("retrieval checkpoint not found", path=self.path)
        from slicecli.retrieval.net import load_retrieval_model  # first: without torch, a one-line error

        import torch

        if mode not in ("eager", "onnx"):
            raise SlicecliError(f"learned encoder: mode must be eager or onnx, got {mode!r}")
        self.tta = tta_views(tta)
        if isinstance(feature_rolls, bool) or feature_rolls not in (1, 2, 4):
            raise SlicecliError(f"learned encoder: feature_rolls must be 1, 2 or 4, got {feature_rolls!r}")
        self.rolls = int(feature_rolls)
        if mode == "onnx":
            from slicecli.learned.onnxrt import onnx_settings

            device = onnx_settings({"device": device}, "learned encoder")["device"]

        if threads:
            torch.set_num_threads(int(threads))
        self.model, _ = load_retrieval_model(self.path)
        self.device = resolve_device(device)
        self.model.to(self.device)
        self.conf = self.model.conf
        if self.rolls > 1 and not (self.conf.tile_polar and self.conf.pool == "flatten"):
            raise SlicecliError(f"learned encoder: feature_rolls needs a polar-tiny layout (tile_polar, "
                                f"pool = flatten); {self.path.name} is not one")
        self.dim = int(self.conf.dim) * (1 + len(self.tta)) * self.rolls
        self.batch_size = max(1, int(batch_size))
        self._digest = file_digest(self.path)
        self.graphs = {}  # view -> OrtGraph (mode=onnx)
        if mode == "onnx":
            from slicecli.learned.onnxrt import graph_for
            from slicecli.retrieval.net import RetrievalView

            for view in ("pano", "tile"):
                graph = RetrievalView(self.model.float(), view, self.rolls)

                def build(graph=graph):
                    return graph, graph.example(), graph.inputs, graph.outputs, graph.dynamic_axes

                name = f"retrieval-{view}" + (f"-rolls{self.rolls}" if self.rolls > 1 else "")
                self.graphs[view] = graph_for(self.path, name, build, export_dir, threads)

    def fingerprint(self) -> str:
        c = self.conf
        return (f"learned:{c.name}:{c.backbone}:dim={self.dim}:ckpt-sha256={self._digest}:"
                f"ground={c.pano_size[0]}x{c.pano_size[1]}:sat={c.tile_size}x{c.tile_size}"
                + "".join(f":tta-{v}" for v in self.tta) + (f":rolls-{self.rolls}" if self.rolls > 1 else ""))

    def _encode(self, paths, size, desc, view):
        import torch

        paths = list(paths)
        views = (None, *self.tta)
        R = self.rolls
        out = np.empty((len(views) * R, len(paths), int(self.conf.dim)), np.float32)
        self.model.eval()
        with progress_bar(desc, len(paths), self.progress) as adv, torch.no_grad():
            for a in range(0, len(paths), self.batch_size):
                chunk = paths[a:a + self.batch_size]
                # resized once, as the trainer's load_images; each view then transforms the network-size
                # image, as augment_pair does (and a look costs a pass, not another full-size resize)
                x0 = imagenet_tensor(np.stack([resize_rgb(read_rgb(p), size) for p in chunk]))
                hwc = x0.permute(0, 2, 3, 1).numpy()  # the pixels in imagenet_tensor's own memory order
                for v, name in enumerate(views):
                    # a view only moves pixels, so it commutes with the per-pixel normalisation (done once);
                    # laid out as imagenet_tensor lays it out, so the network sees the same strides
                    x = (torch.from_numpy(np.ascontiguousarray(TTA_VIEWS[name][view](hwc, 1, 2))).permute(0, 3, 1, 2)
                         if name else x0).to(self.device)
                    if self.graphs:
                        emb = self.graphs[view](x)[0].numpy()
                        emb = emb.transpose(1, 0, 2) if R > 1 else emb[None]
                    else:
                        emb = (self.model.rolled(x, view, R) if R > 1 else self.model(x, view)[None]).float().cpu().numpy()
                    out[v * R:(v + 1) * R, a:a + len(chunk)] = emb
                adv(len(chunk))
        e = [l2_normalise(o, what="learned embeddings", path=self.path) for o in out]
        if len(e) == 1:
            return e[0]
        # V unit vectors side by side over sqrt(V): a unit vector whose dot products are the mean
        # of the views' ones
        return np.ascontiguousarray(np.concatenate(e, axis=1) / np.float32(np.sqrt(len(e))), dtype=np.float32)

    def encode_queries(self, paths, ids=None):
        return self._encode(paths, self.conf.pano_size, "learned: panoramas", "pano")

    def encode_tiles(self, paths, ids=None):
        return self._encode(paths, (self.conf.tile_size, self.conf.tile_size), "learned: tiles", "tile")
