"""Hard negatives and the no-match target of the CCVPE family's ``tiny-match`` config.

**The no-match target.** A slice sample *matches* when the network's tile (rotated and shifted,
frame of :mod:`slicecli.learned.ccvpe.data`) contains both the camera and the slice's target
point (scene position or camera), in output px ``0 <= x, y <= out_size - 1``; otherwise its
target is the heatmap's extra "no location in this tile" bin
(:func:`slicecli.learned.ccvpe.model.joint_log_softmax`).

**Hard negatives** (the tiles that fool the NFA): the two pools of
:mod:`slicecli.learned.negatives` (ring neighbours, retrieval near misses). In training each slice independently sees, with probability ``neg_share``, a negative tile
instead of its positive one (retrieval pool with probability ``neg_retrieval_share`` when it is
non-empty, else the ring), rotated to the slice's reference direction and shifted like a
positive (``+-shift_frac``, no clipping), so that the zero-filled border of a shift says
nothing about the label. Its targets move into the negative tile's frame by the offset of the
two tiles (the camera pixel from lat/lon in both), so the label is the same rule as above.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def to_output(points, angles, shifts, S: int, T: int, O: int):
    """Stored-tile px ``(n, 2)`` -> output px of each slice's rotated (``angles (n,)`` deg),
    resized and shifted (``shifts (n, 2)`` net px) tile."""
    from slicecli.learned.ccvpe.data import to_net
    from slicecli.slicing import rotate_points

    q = np.stack([to_net(rotate_points(points[i], angles[i], S), S, T) for i in range(len(points))])
    return to_net(q + np.asarray(shifts, dtype=np.float64), T, O)


def inside(xy, O: int):
    """Whether output px ``(..., 2)`` lie on the ``O x O`` grid (``0 <= x, y <= O - 1``)."""
    return ((xy >= 0) & (xy <= O - 1)).all(axis=-1)


def add_match_targets(sample: dict, cam, S: int, net, *, pool=None, share: float = 0.0, retrieval_share: float = 0.5,
                      shift_frac: float = 0.0, rng=None) -> dict:
    """Add ``match (n,)`` bool and ``camera (n, 2)`` output px to a
    :func:`~slicecli.learned.ccvpe.data.slice_samples` dict (module doc); with a ``pool`` of
    :class:`NegativeTile` and ``share > 0`` first swap slices' tiles for negatives (``rng``
    draws which slices, which tiles and their shifts). ``cam`` (2,) camera px of the positive
    tile; returns the dict (changed in place: ``tiles``, ``target``, ``shifts``, ``negative``)."""
    from slicecli.images import read_image
    from slicecli.learned.ccvpe.data import rotated_tiles, shift_image

    n, T, O = len(sample["angles"]), net.tile_size, net.out_size
    truth = np.asarray(sample["truth_xy"], dtype=np.float64).copy()
    cams = np.repeat(np.asarray(cam, dtype=np.float64)[None], n, axis=0)
    neg = np.zeros(n, dtype=bool)
    if pool and share > 0:
        neg = rng.random(n) < share
        retr = [t for t in pool if t.kind == "retrieval"]
        ringp = [t for t in pool if t.kind == "ring"] or retr
        cache = {}
        lim = int(math.floor(shift_frac * T))
        for i in np.flatnonzero(neg):
            src = retr if retr and rng.random() < retrieval_share else ringp
            t = src[int(rng.integers(len(src)))]
            if t.path not in cache:
                cache[t.path] = read_image(Path(t.path), "tile")
            tile = rotated_tiles(cache[t.path], [sample["angles"][i]], T)[0]
            d = rng.integers(-lim, lim + 1, size=2) if lim > 0 else np.zeros(2, dtype=np.int64)
            sample["tiles"][i] = shift_image(tile, int(d[0]), int(d[1]))
            sample["shifts"][i] = d
            truth[i] += t.offset
            cams[i] += t.offset
        sample["target"] = to_output(truth, sample["angles"], sample["shifts"], S, T, O)
    camera = to_output(cams, sample["angles"], sample["shifts"], S, T, O)
    sample["camera"] = camera
    sample["negative"] = neg
    sample["match"] = inside(camera, O) & inside(sample["target"], O)
    return sample
