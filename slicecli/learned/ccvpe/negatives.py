"""Hard negatives and the no-match target of the CCVPE family's ``tiny-match`` config.

**The no-match target.** A slice sample *matches* when the network's tile (rotated and shifted,
frame of :mod:`slicecli.learned.ccvpe.data`) contains both the camera and the slice's target
point (scene position or camera), in output px ``0 <= x, y <= out_size - 1``; otherwise its
target is the heatmap's extra "no location in this tile" bin
(:func:`slicecli.learned.ccvpe.model.joint_log_softmax`).

**Hard negatives** (the tiles that fool the NFA): per training panorama two pools of tiles of
its own city whose area does not contain the camera,

* ``ring``: overlapping and adjacent neighbours, tile centre within ``ring`` tile sides of the
  camera (Chebyshev) but the camera outside the tile by more than ``margin`` of a side;
* ``retrieval``: the retrieval's near misses, the tiles of a ``RET.csv`` per city (top-k of the
  shipped polar-tiny encoder on the training panoramas) with the same camera condition.

In training each slice independently sees, with probability ``neg_share``, a negative tile
instead of its positive one (retrieval pool with probability ``neg_retrieval_share`` when it is
non-empty, else the ring), rotated to the slice's reference direction and shifted like a
positive (``+-shift_frac``, no clipping), so that the zero-filled border of a shift says
nothing about the label. Its targets move into the negative tile's frame by the offset of the
two tiles (the camera pixel from lat/lon in both), so the label is the same rule as above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError


@dataclass(frozen=True)
class NegativeTile:
    """A tile of the panorama's city that does not contain its camera: ``path``, ``offset (2,)``
    = camera px in this tile - camera px in the positive tile (px of the stored tile), ``kind``
    ring | retrieval."""

    path: str
    offset: tuple
    kind: str


def camera_pixels(lat, lon, tile_lat, tile_lon, mpp: float, S: int):
    """Camera px ``(Q, N, 2)`` of ``Q`` cameras (deg) in ``N`` VIGOR-layout tiles (centre deg)."""
    from slicecli.geo import latlon_to_tile_pixel

    lat, lon = np.asarray(lat, float)[:, None], np.asarray(lon, float)[:, None]
    x, y = latlon_to_tile_pixel(lat, lon, np.asarray(tile_lat, float)[None], np.asarray(tile_lon, float)[None], mpp, S)
    return np.stack(np.broadcast_arrays(x, y), axis=-1)


def outside(cam, S: int, margin: float):
    """Whether camera px ``(..., 2)`` lies outside the ``S``-px tile by more than ``margin * S``."""
    m = margin * S
    return ((cam < -m) | (cam > S - 1 + m)).any(axis=-1)


def read_ret_tiles(path, k: int) -> dict:
    """``{query_id: [ref_id, ...]}``: the first ``k`` ranks of a ``RET.csv``."""
    import csv

    out = {}
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            for row in csv.DictReader(fh):
                if int(row["rank"]) <= k:
                    out.setdefault(row["query_id"], []).append(row["ref_id"])
    except FileNotFoundError:
        raise SlicecliError("retrieval file for the hard negatives not found", path=path) from None
    except (KeyError, ValueError) as exc:
        raise SlicecliError(f"not a RET.csv (query_id,rank,ref_id,...): {exc}", path=path) from None
    return out


def negative_pools(root, cities, split, *, ring: float = 1.5, margin: float = 0.3, retrieval: str | None = None,
                   topk: int = 5, block: int = 256) -> dict:
    """``{(city, query_id): [NegativeTile, ...]}`` for the queries of ``split`` of each city
    (VIGOR layout: tiles named by their centre lat/lon). ``retrieval``: a ``RET.csv`` path with
    ``{city}`` in it (the near misses), or None. The camera pixels of ``block`` queries in every
    tile at a time (memory O(block N), not O(Q N): the whole (Q, N, 2) float64 array is ~10 GB for
    a VIGOR city); each element is the same elementwise computation as for the whole array."""
    from slicecli.datasets import detect_layout, get_layout, read_split

    if detect_layout(root) != "vigor":
        raise SlicecliError("hard negatives need the VIGOR layout (tiles named by lat/lon)", path=root)
    layout = get_layout("vigor")
    pools = {}
    for city in cities:
        sp = read_split(root, city, split)
        ids, paths, tlat, tlon = layout.list_tiles(root, city)
        S, mpp = sp.info.tile_size, sp.info.meters_per_pixel
        index = {n: i for i, n in enumerate(ids)}
        qs = sp.queries
        near_miss = read_ret_tiles(str(retrieval).format(city=city), topk) if retrieval else {}
        centre = S / 2.0  # the SPEC tile frame's centre
        step = max(int(block), 1)
        for a in range(0, len(qs), step):
            bq = qs[a:a + step]
            cam = camera_pixels([q.lat for q in bq], [q.lon for q in bq], tlat, tlon, mpp, S)
            out = outside(cam, S, margin)
            near = (np.abs(cam - centre).max(axis=-1) <= ring * S)
            for qi, q in enumerate(bq):
                own = np.array([q.gt_x - q.tile_shift[0], q.gt_y - q.tile_shift[1]])
                lst = [NegativeTile(str(paths[j]), tuple(cam[qi, j] - own), "ring")
                       for j in np.flatnonzero(near[qi] & out[qi])]
                for ref in near_miss.get(q.query_id, []):
                    j = index.get(ref)
                    if j is not None and out[qi, j]:
                        lst.append(NegativeTile(str(paths[j]), tuple(cam[qi, j] - own), "retrieval"))
                pools[(city, q.query_id)] = lst
    return pools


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
