"""The training panoramas both learned families read: one :class:`PanoRecord` per query of a
split with its positive tile (paths, camera pixel, tile geometry), and the train / validation
record lists of a training run."""

from __future__ import annotations

from dataclasses import dataclass

from slicecli.errors import SlicecliError


@dataclass
class PanoRecord:
    """What a training panorama needs: paths, camera pixel (px of the stored tile), tile size,
    metres per pixel, the panorama's heading (deg) and the depth unit."""

    query_id: str
    pano_path: str
    tile_path: str
    depth_path: str | None
    cam_x: float
    cam_y: float
    tile_size: int
    meters_per_pixel: float
    heading: float
    depth_unit_m: float
    city: str


def records_from_split(root, city, split) -> list:
    """One :class:`PanoRecord` per query of ``split`` with its positive tile."""
    from slicecli.datasets import read_split

    sp = read_split(root, city, split)
    info = sp.info
    # the camera in the raw tile (DReSS-D's evaluation shift is not applied in training, which
    # shifts tiles itself)
    return [PanoRecord(q.query_id, str(q.pano_path), str(q.positive.path), str(q.depth_path) if q.depth_path else None,
                       q.gt_x - q.tile_shift[0], q.gt_y - q.tile_shift[1], info.tile_size, q.meters_per_pixel or info.meters_per_pixel, q.heading_deg,
                       info.depth_unit_m, city)
            for q in sp.queries]


def training_records(root, cities, split, val_split, limit=None, val_limit=None):
    """``(train, val)`` record lists of both trainers: the first ``limit`` / ``val_limit``
    panoramas of each city's split (``val_split`` None or "none": no validation)."""
    def load(sp, lim):
        out = []
        for c in cities:
            r = records_from_split(root, c, sp)
            out += r[:lim] if lim else r
        return out

    records = load(split, limit)
    if not records:
        raise SlicecliError(f"no training panoramas in split {split} of {', '.join(cities)}")
    return records, (load(val_split, val_limit) if val_split and val_split != "none" else [])
