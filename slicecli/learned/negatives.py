"""Hard negatives of the learned slice families: per training panorama, the tiles of its own
city whose area does not contain its camera (the tiles that fool the NFA), and the uniform
"no evidence" scene points an estimator gives a slice it judges not to be in the tile.

Pools per panorama (:func:`negative_pools`, any layout whose tiles have centres: VIGOR's
names, DReSS-D's ``tl_pos.txt``, a table dataset's tiles.csv; the camera's pixel in a tile is
the local projection around its centre at its m/px, exact for VIGOR and table tiles and within
UTM's grid convergence of DReSS-D's corner registration):

* ``ring``: overlapping and adjacent neighbours, tile centre within ``ring`` tile sides of the
  camera (Chebyshev) but the camera outside the tile by more than ``margin`` of a side;
* ``retrieval``: the retrieval's near misses, the tiles of a ``RET.csv`` per city (top-k of the
  shipped polar-tiny encoder on the training panoramas) with the same camera condition;
* ``sliceloc``: Slice-Loc's own false positives (the paper's suggestion), the tiles a
  ``LOC.csv`` per city (``localize --retrieval RET.csv --topk K`` on the training panoramas)
  accepted with the same camera condition; such a tile is not listed again as ``retrieval``.

Users: the ccvpe family's ``tiny-match`` (:mod:`slicecli.learned.ccvpe.negatives`: its no-match
target in the network's rotated frame) and ``bev-net`` (:mod:`slicecli.learned.bevnet.data`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slicecli.errors import SlicecliError


@dataclass
class NegativePoolConf:
    """The hard-negative pool settings every slice family's train conf takes (a base of
    :class:`slicecli.learned.ccvpe.train.CCVPETrainConf` and
    :class:`slicecli.learned.bevnet.train.BevNetTrainConf`, so the keys stay flat: ``--set
    neg_ring=2``; each family adds how it draws from the pools, e.g. ``neg_share``): the ring of
    neighbours (tile sides, Chebyshev), how far outside the tile the camera must be (share of a
    side), the retrieval's near misses (a RET.csv path with ``{city}``; None: ring only) and
    their top-k."""

    neg_ring: float = 1.5
    neg_margin: float = 0.3
    neg_retrieval: str | None = None
    neg_topk: int = 5

    def negative_pools(self, root, cities, split, *, near_misses: bool = True, mined: str | None = None) -> dict:
        """:func:`negative_pools` with these settings; ``near_misses=False``: ring neighbours
        only (validation panoramas have no retrieval run of their own)."""
        return negative_pools(root, cities, split, ring=self.neg_ring, margin=self.neg_margin, topk=self.neg_topk,
                              retrieval=self.neg_retrieval if near_misses else None, mined=mined)


@dataclass(frozen=True)
class NegativeTile:
    """A tile of the panorama's city that does not contain its camera: ``path``, ``offset (2,)``
    = camera px in this tile - camera px in the positive tile (px of the stored tile), ``kind``
    ring | retrieval | sliceloc."""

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


def tiles_by_query(path, keep, what: str, form: str) -> dict:
    """``{query_id: [ref_id, ...]}`` of the rows of a CSV for which ``keep(row)`` holds, in file
    order; ``what`` names the file in the not-found error, ``form`` its columns in the bad-file one."""
    import csv

    out = {}
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            for row in csv.DictReader(fh):
                if keep(row):
                    out.setdefault(row["query_id"], []).append(row["ref_id"])
    except FileNotFoundError:
        raise SlicecliError(f"{what} not found", path=path) from None
    except (KeyError, ValueError, AttributeError) as exc:
        raise SlicecliError(f"not {form}: bad or missing column {exc}", path=path) from None
    return out


def read_ret_tiles(path, k: int) -> dict:
    """``{query_id: [ref_id, ...]}``: the first ``k`` ranks of a ``RET.csv``."""
    return tiles_by_query(path, lambda row: int(row["rank"]) <= k, "retrieval file for the hard negatives",
                          "a RET.csv (query_id,rank,ref_id,...)")


def read_accepted_tiles(path) -> dict:
    """``{query_id: [ref_id, ...]}``: the pairs a ``LOC.csv`` accepted (its ``accepted`` column)."""
    return tiles_by_query(path, lambda row: row["accepted"].strip().lower() in ("true", "1"),
                          "localization file for the mined negatives", "a LOC.csv (query_id,ref_id,...,accepted)")


def negative_pools(root, cities, split, *, ring: float = 1.5, margin: float = 0.3, retrieval: str | None = None,
                   topk: int = 5, mined: str | None = None, block: int = 256) -> dict:
    """``{(city, query_id): [NegativeTile, ...]}`` for the queries of ``split`` of each city
    (any layout whose tiles have centres; tiles without one are left out). ``retrieval``: a ``RET.csv`` path with
    ``{city}`` in it (the near misses), or None; ``mined``: a ``LOC.csv`` path with ``{city}``
    (Slice-Loc's false positives), or None. The camera pixels of ``block`` queries in every
    tile at a time (memory O(block N), not O(Q N): the whole (Q, N, 2) float64 array is ~10 GB for
    a VIGOR city); each element is the same elementwise computation as for the whole array."""
    from slicecli.datasets import detect_layout, get_layout, read_split

    layout = get_layout(detect_layout(root))
    pools = {}
    for city in cities:
        sp = read_split(root, city, split)
        ids, paths, tlat, tlon = layout.list_tiles(root, city)
        # a tile without a centre (a table dataset's tile without geography) cannot be told to
        # miss the camera: it is no candidate
        keep = np.flatnonzero(np.isfinite(np.asarray(tlat, float)) & np.isfinite(np.asarray(tlon, float)))
        if not keep.size:
            raise SlicecliError(f"hard negatives need the tiles' centres (lat/lon); no tile of {city} has one",
                                path=root)
        ids, paths = [ids[j] for j in keep], [paths[j] for j in keep]
        tlat, tlon = np.asarray(tlat, float)[keep], np.asarray(tlon, float)[keep]
        S = sp.info.tile_size
        mpp = np.asarray(layout.tile_meters_per_pixel(sp.info, ids), float)[None]  # (1, N): per tile
        index = {n: i for i, n in enumerate(ids)}
        qs = sp.queries
        near_miss = read_ret_tiles(str(retrieval).format(city=city), topk) if retrieval else {}
        fooled = read_accepted_tiles(str(mined).format(city=city)) if mined else {}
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
                fp = [j for j in (index.get(ref) for ref in fooled.get(q.query_id, [])) if j is not None and out[qi, j]]
                for ref in near_miss.get(q.query_id, []):
                    j = index.get(ref)
                    if j is not None and out[qi, j] and j not in fp:
                        lst.append(NegativeTile(str(paths[j]), tuple(cam[qi, j] - own), "retrieval"))
                lst += [NegativeTile(str(paths[j]), tuple(cam[qi, j] - own), "sliceloc") for j in fp]
                pools[(city, q.query_id)] = lst
    return pools


def null_points(query_id: str, ref_id: str, n: int, S: int):
    """(n, 2) scene points uniform in the ``S``-px tile, from an RNG seeded by the pair's ids
    (the same pair always gets the same points): what the a-contrario test assumes of a slice
    that carries no evidence about the tile."""
    import zlib

    rng = np.random.default_rng(zlib.crc32(f"{query_id}\x00{ref_id}".encode("utf-8")))
    return rng.uniform(0.0, float(S), size=(n, 2))
