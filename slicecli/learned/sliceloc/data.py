"""The Slice-Loc family's network inputs (the public inference pipeline) and training targets.

Inputs, per pair (facts of the public datasets.py / Sliced_Pose_Estimation.py, SPEC 5.6):

1. the ``n`` slices of the ``slice-loc`` preset (:data:`SLICING`: 512 x 512, FoV 90, 30 deg
   down, slice ``i`` centred on panorama column ``i W / n``), RGB;
2. per slice, the tile as the public ``SkyMapLocation`` prepares it (:func:`prepare_tile`):
   translated by the experiment's shift (PIL affine, bilinear), rotated counter-clockwise by
   ``90 + 360 i / n`` (+ the prior heading; PIL ``rotate``: nearest, same size, about the
   centre), centre-cropped to ``crop`` px (640), resized to 512 (PIL bilinear).

Training targets (the public SkyMapDataset, :func:`sliceloc_samples`): the slice's scene point
(or the camera) shifted and turned with the tile as a Gaussian on the 512 grid
(:func:`location_target`), and the orientation ``90 + r`` as (cos, sin) and as weights of the
two nearest of 16 bins (:func:`orientation_bins`).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.images import read_image
from slicecli.learned.sliceloc.model import N_BINS
from slicecli.slicing import SliceConf

SLICING = SliceConf(n=12, hfov=90.0, vfov=90.0, pitch=30.0, size=512, convention="slice-loc")
PUBLIC_CROP = 640  # px of the (shifted, rotated) raw tile the public dataset keeps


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
    from slicecli.slicing import make_slices

    slices = make_slices(pano, replace(SLICING, n=n))[..., ::-1]
    tiles = np.stack([prepare_tile(tile, i, n, prior, shift, crop) for i in range(n)])
    return slices, tiles


# --------------------------------------------------------------------------------------------
# training targets
def public_rotate(xy, centre: float, angle_deg: float):
    """The public ``rotate_point``: ``[[cos t, sin t], [-sin t, cos t]] (p - c) + c`` (a
    counter-clockwise turn on screen by ``angle``, as PIL rotates the tile)."""
    t = math.radians(angle_deg)
    d = np.asarray(xy, dtype=np.float64) - centre
    return np.stack([math.cos(t) * d[..., 0] + math.sin(t) * d[..., 1],
                     -math.sin(t) * d[..., 0] + math.cos(t) * d[..., 1]], axis=-1) + centre


def location_target(d, crop: float, sigma: float = 4.0, size: int = 512):
    """The public Gaussian location target of an offset ``d = (dx, dy)`` from the turned tile's
    centre (raw px): (size, size) float32, peak 1 at about ``size/2 + d size / crop``."""
    ox = int(-d[0] * size / crop)
    oy = int(-d[1] * size / crop)
    x, y = np.meshgrid(np.linspace(-size / 2 + ox, size / 2 + ox, size), np.linspace(-size / 2 + oy, size / 2 + oy, size))
    return np.exp(-(x * x + y * y) / (2.0 * sigma ** 2)).astype(np.float32)


def orientation_bins(angle: float) -> np.ndarray:
    """(16,) weights of the public binning of an orientation ``angle`` (deg in [0, 360])."""
    w = np.zeros(N_BINS)
    index, ratio = int(angle // 22.5), (angle % 22.5) / 22.5
    if index == 0:
        w[0], w[15] = 1.0 - ratio, ratio
    else:
        w[(16 - index) % N_BINS], w[(16 - index - 1) % N_BINS] = 1.0 - ratio, ratio
    return w


def wrap_orientation(a: float) -> float:
    """The public wrap of ``90 + r`` into [0, 360]."""
    return a + 360.0 if a < 0 else (a - 360.0 if a > 360 else a)


def sliceloc_samples(rec, conf, *, rotation: float, rng):
    """The ``n`` samples of one panorama ``rec`` (a :class:`~slicecli.learned.records.PanoRecord`)
    under ``conf`` (a :class:`~slicecli.learned.sliceloc.train.SliceLocTrainConf`), rolled by
    ``rotation`` deg, tile shifts drawn from ``rng`` (dict of numpy arrays, only the slices whose target
    lies in the 512 frame): ``slices, tiles (k, 512, 512, 3)`` uint8 RGB, ``gauss (k, 512, 512)``,
    ``bins (k, 16)``, ``ori (k, 2)``."""
    from slicecli.datasets import load_depth
    from slicecli.slicing import make_slices, roll_panorama, scene_positions

    n, S = conf.slices, rec.tile_size
    crop = S if S < PUBLIC_CROP else PUBLIC_CROP
    pano, roll = roll_panorama(read_image(rec.pano_path, "panorama"), rotation)
    heading = (roll + rec.heading) % 360.0
    sc = replace(SLICING, n=n)
    if conf.supervision == "scene":
        if not rec.depth_path:
            raise SlicecliError("scene supervision needs a depth map for every training panorama "
                                "(or --supervision camera)", path=rec.pano_path)
        depth, _ = roll_panorama(load_depth(rec.depth_path, rec.depth_unit_m, pano.shape), rotation)
        truth, _ = scene_positions(depth, replace(sc, size=conf.scene_size, window_m=conf.scene_window_m),
                                   (rec.cam_x, rec.cam_y), rec.meters_per_pixel, heading, S)
    else:
        truth = np.tile([[rec.cam_x, rec.cam_y]], (n, 1))
    tile = read_image(rec.tile_path, "tile")
    slices = make_slices(pano, sc)[..., ::-1]
    shifts = rng.uniform(-conf.shift_px, conf.shift_px, (n, 2)) * crop / PUBLIC_CROP
    o = wrap_orientation(90.0 + ((roll + 180.0) % 360.0 - 180.0))
    keep, tiles, gauss = [], [], []
    for i in range(n):
        p = public_rotate(truth[i] + shifts[i], S / 2.0, tile_rotation(i, n, rec.heading))
        d = p - S / 2.0
        if np.any(np.abs(d * 512.0 / crop) > 255.0):
            continue  # the target left the network's frame
        keep.append(i)
        tiles.append(prepare_tile(tile, i, n, rec.heading, shifts[i], crop))
        gauss.append(location_target(d, crop, conf.sigma_px))
    k = len(keep)
    return {"slices": np.ascontiguousarray(slices[keep]), "tiles": np.stack(tiles) if k else np.zeros((0, 512, 512, 3), np.uint8),
            "gauss": np.stack(gauss) if k else np.zeros((0, 512, 512), np.float32),
            "bins": np.tile(orientation_bins(o), (k, 1)), "ori": np.tile([math.cos(math.radians(o)), math.sin(math.radians(o))], (k, 1))}
