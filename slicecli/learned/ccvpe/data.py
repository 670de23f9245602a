"""Network inputs and training targets of the CCVPE family (:class:`~slicecli.learned.ccvpe.model.CCVPENet`).

**The rotated frame.** Slice ``i`` of a panorama with prior heading ``prior`` looks along
``prior + 360 i / n`` (the true heading differs by the orientation noise). Before the network
sees the tile it is rotated clockwise by ``angle_i = reference_rotation_deg(i, n, prior)``
(:func:`slicecli.slicing.rotate_tile`, about the tile centre ``S/2``), so every slice looks
towards azimuth 90 deg (east, +x) up to the noise, then resized from ``S`` to ``T = tile_size``
px. A point ``p`` of the original tile (px) is at ``q = to_net(rotate_points(p, angle_i, S))``
in the network's tile, and the slice's viewing azimuth ``a`` becomes ``a + angle_i``; the
heatmap / orientation field (``out_size`` px) live in the same frame scaled to ``out_size``.
Inference undoes it: :func:`from_net` then :func:`slicecli.slicing.restore_points`, and the
slice's camera heading is ``(a_net - angle_i) - 360 i / n``.

Scaling is pixel-centre aligned as ``cv2.resize``: ``x_T = (x_S + 0.5) T / S - 0.5``.

Targets: the slice's scene position (mean ground point of its valid-depth pixels,
:func:`slicecli.slicing.scene_positions`, the paper's supervision) or the camera position (the
ablation), and the viewing azimuth. Augmentations: the panorama's seeded roll (orientation
noise, as CCVPE) and, in training only, an integer shift of the network tile within
``+-shift_frac * T`` (the target moves with it and stays inside the tile).
"""

from __future__ import annotations

import math

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.images import read_image
from slicecli.learned.records import PanoRecord


def to_net(xy, src: float, dst: float):
    """(..., 2) px of a ``src``-sided image -> px of its ``dst``-sided resize (centre aligned)."""
    return (np.asarray(xy, dtype=np.float64) + 0.5) * (dst / src) - 0.5


def from_net(xy, src: float, dst: float):
    """Inverse of :func:`to_net`: px of the ``dst``-sided resize -> px of the ``src`` image."""
    return (np.asarray(xy, dtype=np.float64) + 0.5) * (src / dst) - 0.5


def image_tensor(imgs):
    """(B, H, W, 3) uint8 BGR (OpenCV) -> (B, 3, H, W) float32 ImageNet-normalised RGB tensor."""
    from slicecli.learned.runtime import imagenet_tensor

    return imagenet_tensor(np.asarray(imgs)[..., ::-1])


def rotated_tiles(tile, angles, T: int):
    """tile (S, S, 3) uint8 -> (len(angles), T, T, 3) uint8: rotated clockwise by each angle
    (deg) about ``S/2`` at full resolution, then area-resized to ``T``."""
    import cv2

    from slicecli.slicing import rotate_tile

    S = tile.shape[0]
    interp = cv2.INTER_AREA if T < S else cv2.INTER_LINEAR
    return np.stack([cv2.resize(rotate_tile(tile, a), (T, T), interpolation=interp) for a in angles])


def shift_image(img, dx: int, dy: int):
    """(H, W, C) image translated by integer (dx, dy) px, zero fill: pixel (c, r) -> (c+dx, r+dy)."""
    out = np.zeros_like(img)
    H, W = img.shape[:2]
    xs, xd = (slice(0, W - dx), slice(dx, W)) if dx >= 0 else (slice(-dx, W), slice(0, W + dx))
    ys, yd = (slice(0, H - dy), slice(dy, H)) if dy >= 0 else (slice(-dy, H), slice(0, H + dy))
    out[yd, xd] = img[ys, xs]
    return out


def slice_samples(rec: PanoRecord, slicing, net, *, rotation: float, supervision: str = "scene",
                 shift_frac: float = 0.0, rng=None, scene_size: int = 256):
    """The ``n`` training samples of one panorama.

    rotation: orientation noise (deg; the panorama is rolled by it); shift_frac, rng: the
    translation augmentation (:func:`random_shifts`, none when ``shift_frac`` is 0); scene_size:
    the slice side at which the scene positions are averaged (px; the mean barely depends on
    it, the cost does). Returns a dict of numpy arrays:
    ``slices (n, s, s, 3)`` uint8, ``tiles (n, T, T, 3)`` uint8, ``target (n, 2)`` in output px
    (rotated + shifted frame), ``shifts (n, 2)`` int net-tile px, ``azimuth (n,)`` deg (rotated frame), ``truth_xy (n, 2)`` tile px
    (original frame), ``heading`` deg (true camera heading), ``angles (n,)`` deg.
    """
    from dataclasses import replace

    from slicecli.datasets import load_depth
    from slicecli.slicing import make_slices, reference_rotation_deg, roll_panorama, rotate_points, scene_positions

    pano = read_image(rec.pano_path, "panorama")
    tile = read_image(rec.tile_path, "tile")
    pano, heading = roll_panorama(pano, rotation)
    heading = (heading + rec.heading) % 360.0
    n, S, T, O = slicing.n, rec.tile_size, net.tile_size, net.out_size
    cam = np.array([rec.cam_x, rec.cam_y])
    if supervision == "scene":
        if not rec.depth_path:
            raise SlicecliError("scene-position supervision needs a depth map per panorama "
                                "(none found; use --supervision camera)", query=rec.query_id)
        depth, _ = roll_panorama(load_depth(rec.depth_path, rec.depth_unit_m, pano.shape), rotation)
        truth, _ = scene_positions(depth, replace(slicing, size=scene_size), cam, rec.meters_per_pixel, heading, S)
    elif supervision == "camera":
        truth = np.repeat(cam[None], n, axis=0)
    else:
        raise SlicecliError(f"supervision must be scene or camera, got {supervision!r}")
    slices = make_slices(pano, replace(slicing, size=net.slice_size))
    angles = np.array([reference_rotation_deg(i, n, rec.heading) for i in range(n)])
    tiles = rotated_tiles(tile, angles, T)
    target_t = np.stack([to_net(rotate_points(truth[i], angles[i], S), S, T) for i in range(n)])
    shifts = np.zeros((n, 2), dtype=np.int64)
    if shift_frac > 0:
        shifts = random_shifts(rng, target_t, T, shift_frac)
        tiles = np.stack([shift_image(t, int(dx), int(dy)) for t, (dx, dy) in zip(tiles, shifts)])
        target_t = target_t + np.asarray(shifts, dtype=np.float64)
    azimuth = (heading + 360.0 * np.arange(n) / n + angles) % 360.0
    return {"slices": slices, "tiles": tiles, "target": to_net(target_t, T, O), "azimuth": azimuth,
            "truth_xy": truth, "heading": heading, "angles": angles, "shifts": shifts}


def ground_panorama(pano, net):
    """The whole-panorama network's ground input: (H, W, 3) panorama -> (s, 2s, 3) uint8,
    ``s = net.slice_size`` (area-resized; the column layout, hence the heading, is kept)."""
    import cv2

    s = net.slice_size
    interp = cv2.INTER_AREA if pano.shape[0] > s else cv2.INTER_LINEAR
    return cv2.resize(pano, (2 * s, s), interpolation=interp)


def panorama_inputs(pano, tile, prior: float, net):
    """Inputs of the whole-panorama network for one pair: ``ground (1, s, 2s, 3)``,
    ``tiles (1, T, T, 3)`` rotated so that the panorama's prior centre direction looks along
    90 deg (the reference rotation of "slice 0" of a one-slice cut), ``angles (1,)`` deg."""
    from slicecli.slicing import reference_rotation_deg

    angles = np.array([reference_rotation_deg(0, 1, prior)])
    return ground_panorama(pano, net)[None], rotated_tiles(tile, angles, net.tile_size), angles


def panorama_sample(rec: PanoRecord, net, *, rotation: float, shift_frac: float = 0.0, rng=None):
    """The one training sample of a panorama for the whole-panorama (single-shot) network,
    supervised by the camera position (CCVPE). Same keys and frames as :func:`slice_samples`
    with ``n = 1``; ``slices`` holds the (1, s, 2s, 3) panorama."""
    from slicecli.slicing import roll_panorama, rotate_points

    pano = read_image(rec.pano_path, "panorama")
    tile = read_image(rec.tile_path, "tile")
    pano, heading = roll_panorama(pano, rotation)
    heading = (heading + rec.heading) % 360.0
    S, T, O = rec.tile_size, net.tile_size, net.out_size
    truth = np.array([[rec.cam_x, rec.cam_y]])
    ground, tiles, angles = panorama_inputs(pano, tile, rec.heading, net)
    target_t = to_net(rotate_points(truth, angles[0], S), S, T)
    shifts = np.zeros((1, 2), dtype=np.int64)
    if shift_frac > 0:
        shifts = random_shifts(rng, target_t, T, shift_frac)
        tiles = np.stack([shift_image(tiles[0], int(shifts[0, 0]), int(shifts[0, 1]))])
        target_t = target_t + np.asarray(shifts, dtype=np.float64)
    azimuth = (heading + angles) % 360.0
    return {"slices": ground, "tiles": tiles, "target": to_net(target_t, T, O), "azimuth": azimuth,
            "truth_xy": truth, "heading": heading, "angles": angles, "shifts": shifts}


def random_shifts(rng, target_t, T: int, frac: float):
    """(n, 2) integer shifts in ``+-frac T`` px (net tile), clipped so that every shifted target
    stays at least 1 px inside the tile."""
    lim = int(math.floor(frac * T))
    if lim <= 0:
        return np.zeros((len(target_t), 2), dtype=np.int64)
    s = rng.integers(-lim, lim + 1, size=(len(target_t), 2))
    lo = np.ceil(1.0 - target_t)
    hi = np.floor(T - 2.0 - target_t)
    return np.clip(s, np.minimum(lo, 0), np.maximum(hi, 0)).astype(np.int64)
