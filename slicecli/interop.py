"""Stage: import-poses — per-slice outputs of other tools -> the slice-pose CSV (SPEC 5.2).

``slice-loc-npy``: the public Slice-Loc code writes ``Pose3DoF/<flag>.npy`` per panorama, an
``n x 4`` float array ``x, y, cos, sin`` per slice in that slice's rotated ``F x F`` frame
(F = 512). Restoration (SPEC 5.4): rotate ``(x, y)`` about ``(F/2, F/2)`` with
``[[cos t, sin t], [-sin t, cos t]]`` where ``t = -w`` and ``w = 360 i / n + 90`` wrapped to
``(0, 360]``; the orientation ``o = atan2(sin, cos)`` in ``[0, 360)``; ``o + 90`` is the azimuth
public slice 0 looks along.

Slice order. The public preprocessing centres slice ``i`` on panorama column ``i W / n`` (slice 0
on column 0), and its panoramas (DReSS-D, like VIGOR) have north at the centre column: column 0
faces ``psi - 180``, so public slice ``i`` looks along ``psi + 180 + 360 i / n`` (confirmed by the
public OSA, whose scene-to-camera ray of slice ``i`` is ``360 i / n + o - 90``, and by its depth
reader, which gives column 0 the azimuth -180). In this project's convention slice ``k`` looks along
``psi + 360 k / n``: our slice ``k`` is public slice ``(k + n/2) mod n`` and the camera heading is
``o + 90 - 180``. OSA-CVL gives the same position and NFA either way (the rays are the same);
only the heading and the slice labels differ, and in this convention the heading compares with
the panorama's true heading. :func:`slice_loc_poses` does both steps; it is the one conversion
used by ``import-poses`` and by the ``slice-loc`` estimator.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError

FORMATS = ("slice-loc-npy",)


@dataclass
class ImportConf:
    """frame_size: side of the rotated slice frame (px); tile_size: side of the tile the poses
    should be expressed in (px); crop: the frame shows the centre ``crop`` px of that tile
    (None = all of it: scale = tile_size / frame_size); skip_bad: skip bad files."""

    format: str = "slice-loc-npy"
    frame_size: float = 512.0
    tile_size: float | None = None
    crop: float | None = None
    skip_bad: bool = False


def restore_slice_loc(arr, frame_size: float = 512.0, prior: float = 0.0):
    """Rotation restoration of one Slice-Loc ``(n, 4)`` array, in the public slice order.

    prior: the prior camera heading the tiles were rotated for (deg; 0 in the public code, where
    slice ``i``'s tile is turned counter-clockwise by ``90 + 360 i / n + prior``).
    Returns ``xy (n, 2)`` in the unrotated ``frame_size`` tile frame (px) and ``heading (n,)``
    = ``o + 90 + prior``, the azimuth public slice 0 looks along (deg in [0, 360)).
    """
    arr = np.asarray(arr, dtype=np.float64)
    n = arr.shape[0]
    w = np.mod(360.0 * np.arange(n) / n + 90.0 + prior, 360.0)
    w = np.where(w == 0.0, 360.0, w)  # (0, 360], as the reference wraps it
    t = np.deg2rad(-w)
    c0 = frame_size / 2.0
    dx, dy = arr[:, 0] - c0, arr[:, 1] - c0
    x = np.cos(t) * dx + np.sin(t) * dy + c0
    y = -np.sin(t) * dx + np.cos(t) * dy + c0
    o = np.mod(np.rad2deg(np.arctan2(arr[:, 3], arr[:, 2])), 360.0)
    return np.stack([x, y], axis=1), np.mod(o + 90.0 + prior, 360.0)


def centre_crop_offset(size: int, crop: int) -> int:
    """Left/top offset (px) of torchvision's centre crop of ``crop`` px from ``size`` px (the
    public dataset's ``TF.center_crop``; negative: the crop is larger, zero-padded)."""
    if crop > size:
        return -((crop - size) // 2)
    return int(round((size - crop) / 2.0))


def slice_loc_poses(arr, frame_size: float = 512.0, tile_size: float | None = None, crop: float | None = None,
                    prior: float = 0.0):
    """Public Slice-Loc ``(n, 4)`` output -> this project's slice poses (module doc).

    The ``frame_size`` frame shows the centre ``crop`` px of a ``tile_size`` tile (the public
    dataset centre-crops 640 px and resizes to 512; crop None = the whole tile; tile_size None
    = keep frame px). Returns ``xy (n, 2)`` tile px and ``heading (n,)`` deg, in our slice order
    (slice ``k`` = public slice ``(k + n/2) mod n``). n must be even.
    """
    arr = np.asarray(arr, dtype=np.float64)
    n = arr.shape[0]
    if n % 2:
        raise SlicecliError(f"{n} slices: the public slice order maps onto this project's only for an even n")
    xy, heading = restore_slice_loc(arr, frame_size, prior)
    if tile_size is not None:
        c = int(tile_size if crop is None else crop)
        xy = xy * (c / frame_size) + centre_crop_offset(int(tile_size), c)
    k = (np.arange(n) + n // 2) % n
    return xy[k], np.mod(heading[k] - 180.0, 360.0)


def _load_one(path: Path):
    from slicecli.formats import load_npy

    arr = load_npy(path)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise SlicecliError(f"expected an n x 4 array (x, y, cos, sin), got shape {arr.shape}", path=path)
    if arr.shape[0] < 3:
        raise SlicecliError(f"{arr.shape[0]} slice(s); OSA-CVL needs at least 3", path=path)
    if arr.shape[0] % 2:
        raise SlicecliError(f"{arr.shape[0]} slices: the public slice order maps onto this project's only for "
                            "an even count", path=path)
    if not np.issubdtype(arr.dtype, np.number):
        raise SlicecliError(f"expected a numeric array, got dtype {arr.dtype}", path=path)
    if not np.isfinite(arr).all():
        r = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise SlicecliError(f"non-finite value in slice {r}", path=path)
    if np.all(np.hypot(arr[:, 2], arr[:, 3]) == 0):
        raise SlicecliError("orientation (cos, sin) is zero for every slice", path=path)
    return arr


def main(conf, src_dir, out) -> Path:
    """Convert every ``*.npy`` in ``src_dir`` (query_id = file stem) to a slice-pose CSV."""
    conf = conf if isinstance(conf, ImportConf) else ImportConf(**(conf or {}))
    return import_dir(conf, src_dir, out)[0]


def import_dir(conf: ImportConf, src_dir, out):
    from slicecli.formats import write_slice_poses

    if conf.format not in FORMATS:
        raise SlicecliError(f"unknown format {conf.format!r}; known: {', '.join(FORMATS)}")
    src = Path(src_dir)
    if not src.is_dir():
        raise SlicecliError("not a directory" if src.exists() else "directory not found", path=src)
    files = sorted(src.glob("*.npy"))
    if not files:
        raise SlicecliError("no .npy files in directory", path=src)
    records, skipped = [], []
    for f in files:
        try:
            arr = _load_one(f)
        except SlicecliError as err:
            if not conf.skip_bad:
                raise
            skipped.append(str(err))
            continue
        xy, hd = slice_loc_poses(arr, conf.frame_size, conf.tile_size, conf.crop)
        records.append((f.stem, "", xy, hd, None))
    if not records:
        raise SlicecliError(f"no usable file ({len(skipped)} skipped)", path=src)
    return write_slice_poses(out, records), len(records), skipped


def to_slice_loc(xy, heading, frame_size: float = 512.0, tile_size: float | None = None, crop: float | None = None,
                 prior: float = 0.0) -> np.ndarray:
    """The inverse of :func:`slice_loc_poses`: our slice poses (tile px, our order and heading)
    -> the public ``(n, 4)`` Pose3DoF array (``x, y`` in each slice's rotated frame, ``cos, sin``)."""
    xy = np.asarray(xy, dtype=np.float64)
    heading = np.asarray(heading, dtype=np.float64)
    n = len(heading)
    if n % 2:
        raise SlicecliError(f"{n} slices: the public slice order maps onto this project's only for an even n")
    i = (np.arange(n) + n // 2) % n  # public slice i = our slice (i + n/2) mod n
    p, hd = xy[i], heading[i] + 180.0
    if tile_size is not None:
        c = int(tile_size if crop is None else crop)
        p = (p - centre_crop_offset(int(tile_size), c)) * (frame_size / c)
    w = np.mod(360.0 * np.arange(n) / n + 90.0 + prior, 360.0)
    w = np.where(w == 0.0, 360.0, w)
    t = np.deg2rad(-w)
    c0 = frame_size / 2.0
    dx, dy = p[:, 0] - c0, p[:, 1] - c0
    # the restoration is R(t) (p - c0) + c0 with R orthonormal: apply its transpose
    x = np.cos(t) * dx - np.sin(t) * dy + c0
    y = np.sin(t) * dx + np.cos(t) * dy + c0
    o = np.deg2rad(hd - 90.0 - prior)
    return np.stack([x, y, np.cos(o), np.sin(o)], axis=1)


def export_dir(poses_csv, out_dir, *, frame_size: float = 512.0, tile_size: float | None = None,
               crop: float | None = None) -> tuple:
    """``export-poses --format slice-loc-npy``: one ``<query_id>.npy`` per query of a slice-pose
    CSV (e.g. ``LOC.poses.csv``), in the public layout; written into a folder swapped in
    atomically. A query with several references is refused (the public layout has one pose
    file per panorama). Returns ``(out_dir, count)``."""
    from slicecli.atomic import atomic_dir
    from slicecli.formats import read_slice_poses

    sp = read_slice_poses(poses_csv)
    seen = {}
    for q in sp.queries:
        if q.query_id in seen and seen[q.query_id] != q.ref_id:
            raise SlicecliError(f"query {q.query_id} has poses against several references ({seen[q.query_id]}, "
                                f"{q.ref_id}); the public layout holds one per panorama: export a positives run",
                                path=poses_csv)
        seen[q.query_id] = q.ref_id
    arrays = {q.query_id: to_slice_loc(q.xy, q.heading, frame_size, tile_size, crop) for q in sp.queries}
    out = Path(out_dir)
    with atomic_dir(out) as tmp:
        for qid, a in arrays.items():
            if "/" in qid or qid.startswith("."):
                raise SlicecliError(f"query id {qid!r} cannot be a file name", path=poses_csv)
            np.save(tmp / f"{qid}.npy", a)
    return out, len(arrays)
