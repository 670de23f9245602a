"""``--estimator slice-loc``: the public Slice-Loc inference pipeline around :class:`SliceLocNet`.

Per pair (facts of the public datasets.py / Sliced_Pose_Estimation.py, SPEC 5.6):

1. the ``n`` slices of the ``slice-loc`` preset (:data:`SLICING`: 512 x 512, FoV 90, 30 deg
   down, slice ``i`` centred on panorama column ``i W / n``), RGB, ImageNet-normalised;
2. per slice, the tile as the public ``SkyMapLocation`` prepares it (:func:`prepare_tile`):
   translated by the experiment's shift (PIL affine, bilinear), rotated counter-clockwise by
   ``90 + 360 i / n`` (+ the prior heading; PIL ``rotate``: nearest, same size, about the
   centre), centre-cropped to ``crop`` px (640), resized to 512 (PIL bilinear), normalised;
3. one forward pass for the ``n`` slices (several pairs per pass with ``--batch``), the public
   read-out (:func:`slicecli.learned.sliceloc.read_out`: heatmap argmax as (col, row), the
   orientation field there) -> the public ``(n, 4)`` Pose3DoF array;
4. :func:`slicecli.interop.slice_loc_poses`, the same conversion as ``import-poses``: tile px, this
   project's slice order and heading.

Settings (``--estimator-set KEY=VALUE``): ``weights`` (checkpoint, required), ``device``
(auto|cpu|cuda...), ``threads`` (CPU threads), ``precision`` (float32 | float64), ``crop`` (px
of the tile the network sees: ``auto`` = 640 as the public code, or the whole tile when it is
smaller than that; a number; ``tile`` = the whole tile).
"""

from __future__ import annotations

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.learned.runtime import imagenet_tensor, runtime_settings
from slicecli.slicing import SliceConf

SLICING = SliceConf(n=12, hfov=90.0, vfov=90.0, pitch=30.0, size=512, convention="slice-loc")
PUBLIC_CROP = 640  # px of the (shifted, rotated) raw tile the public dataset keeps
KNOWN = ("weights", "device", "threads", "precision", "crop")


def tile_rotation(i: int, n: int, prior: float = 0.0) -> float:
    """Counter-clockwise rotation (deg) of slice ``i``'s tile: the slice then looks east."""
    return (90.0 + 360.0 * i / n + prior) % 360.0


def prepare_tile(tile, i: int, n: int, prior: float = 0.0, shift=(0.0, 0.0), crop: int = PUBLIC_CROP,
                 out: int = 512):
    """Slice ``i``'s network tile as the public dataset makes it.

    tile: (S, S, 3) uint8 BGR; shift: the experiment's translation (px of the raw tile; the
    camera then sits ``shift`` from where it was). Returns (out, out, 3) uint8 RGB.
    """
    from PIL import Image

    from slicecli.interop import centre_crop_offset

    img = Image.fromarray(np.ascontiguousarray(tile[..., ::-1]))
    sx, sy = float(shift[0]), float(shift[1])
    if sx or sy:
        img = img.transform(img.size, Image.AFFINE, (1, 0, -sx, 0, 1, -sy), resample=Image.BILINEAR)
    img = img.rotate(tile_rotation(i, n, prior))  # nearest, same size, counter-clockwise
    o = centre_crop_offset(img.size[0], crop)
    img = img.crop((o, o, o + crop, o + crop))  # outside the tile: zeros, as torchvision pads
    return np.asarray(img.resize((out, out), Image.BILINEAR))


def pair_inputs(pano, tile, n: int, prior: float = 0.0, shift=(0.0, 0.0), crop: int = PUBLIC_CROP):
    """One pair's network inputs: ``(slices (n, 512, 512, 3), tiles (n, 512, 512, 3))`` uint8 RGB.

    pano: (H, W, 3) uint8 BGR, north-centred and rolled by the orientation noise (its centre
    column faces the unknown true heading, ``prior`` +- the noise)."""
    from dataclasses import replace

    from slicecli.slicing import make_slices

    slices = make_slices(pano, replace(SLICING, n=n))[..., ::-1]
    tiles = np.stack([prepare_tile(tile, i, n, prior, shift, crop) for i in range(n)])
    return slices, tiles


def predict(net, slices, tiles, device="cpu"):
    """Forward + public read-out. slices, tiles (B, 512, 512, 3) uint8 RGB -> (B, 4) float64
    ``x, y, cos, sin`` (512-frame px) and the softmax peak (B,)."""
    import torch

    from slicecli.learned.sliceloc import read_out

    p0 = next(net.parameters(), None)
    dtype = torch.float32 if p0 is None else p0.dtype
    with torch.inference_mode():
        _, heatmap, ori = net(imagenet_tensor(slices, dtype).to(device), imagenet_tensor(tiles, dtype).to(device))[:3]
        peak = heatmap.flatten(1).amax(dim=1).double().cpu().numpy()
        return read_out(heatmap, ori), peak


class SliceLocEstimator:
    """The published Slice-Loc model as a slice-pose estimator (module doc)."""

    name = "slice-loc"
    needs_images = True
    batched = True

    def __init__(self, conf=None):
        from slicecli.learned.sliceloc import load_sliceloc

        d = dict(conf or {})
        unknown = sorted(set(d) - set(KNOWN))
        if unknown:
            raise SlicecliError(f"unknown slice-loc estimator setting(s) {', '.join(unknown)}; known: {', '.join(KNOWN)}")
        if not d.get("weights"):
            raise SlicecliError("the slice-loc estimator needs --estimator-set weights=model.pt "
                                "(a released Slice-Loc checkpoint or one from slicecli train slice --config slice-loc)")
        self.device, dtype = runtime_settings(d, "slice-loc")
        self.crop = self._crop_setting(d.get("crop", "auto"))
        self.weights = str(d["weights"])
        self.net = load_sliceloc(self.weights, device=self.device).to(dtype)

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
    def from_net(cls, net, device: str = "cpu", crop="auto"):
        """An estimator around an in-memory network (tests, notebooks): no checkpoint file."""
        self = cls.__new__(cls)
        self.net, self.device, self.weights, self.crop = net, device, None, cls._crop_setting(crop)
        return self

    def run_many(self, items, single_shot: bool = True):
        """list of PairInput -> list of (SlicePoses, None): all slices of all pairs in one pass.
        The public model has no whole-panorama (single-shot) pose."""
        from slicecli.estimators import SlicePoses
        from slicecli.interop import slice_loc_poses

        prepared = []
        for it in items:
            if it.pano is None or it.tile is None:
                raise SlicecliError("the slice-loc estimator needs the panorama and the tile", query=it.query_id)
            prepared.append(pair_inputs(it.pano, it.tile, it.slicing.n, it.prior_heading,
                                        crop=self.crop_for(it.tile.shape[0])))
        if not prepared:
            return []
        arr, peak = predict(self.net, np.concatenate([p[0] for p in prepared]),
                            np.concatenate([p[1] for p in prepared]), self.device)
        out, k = [], 0
        for it in items:
            n, S = it.slicing.n, it.tile.shape[0]
            a = arr[k:k + n]
            xy, heading = slice_loc_poses(a, 512.0, S, self.crop_for(S), it.prior_heading)
            order = (np.arange(n) + n // 2) % n  # the same relabelling as the poses
            out.append((SlicePoses(xy, heading, peak[k:k + n][order], {"pose3dof": a}), None))
            k += n
        return out

    def run(self, item, single_shot: bool = True):
        return self.run_many([item], single_shot)[0]
