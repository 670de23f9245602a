"""Stage: slice — one panorama -> its ``n`` perspective slices as lossless PNGs + ``slices.json``.

To look at what a slice model sees, or to feed another tool. ``DIR/<i>.png`` (i = 0..n-1, the
preset's own order: slice-loc's slice 0 is centred on the panorama's column 0) and
``DIR/slices.json``: the panorama, the preset and, per slice, its file, central azimuth in this
project's convention (deg clockwise from north, for a panorama whose centre column faces
``heading``), pitch, FoV and size, and with a depth map the mean ground offset of what it sees
(metres east/north of the camera, :func:`slicecli.slicing.scene_offsets`) and how many pixels had
depth. Outputs appear atomically (a failed run leaves no partial folder).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from pathlib import Path

from slicecli.errors import SlicecliError


@dataclass
class SliceExportConf:
    """preset: default | slice-loc; n/size override the preset's; rotation (deg): the slice-loc
    offset of slice 0 from column 0 (the public preprocessing's orientation-noise draw);
    heading (deg): the azimuth the panorama's centre column faces; depth_unit_m: metres per
    unit of a 16-bit PNG depth map."""

    preset: str = "slice-loc"
    n: int | None = None
    size: int | None = None
    rotation: float = 0.0
    heading: float = 0.0
    depth_unit_m: float = 0.01


def main(conf: SliceExportConf, pano_path, out_dir, depth_path=None) -> Path:
    """Write the slices of ``pano_path`` into ``out_dir``; returns ``out_dir/slices.json``."""
    import cv2

    from slicecli.slicing import PRESETS, make_slices, scene_offsets, slice_azimuths

    if conf.preset not in PRESETS:
        raise SlicecliError(f"unknown slicing preset {conf.preset!r}; known: {', '.join(PRESETS)}")
    sc = PRESETS[conf.preset]
    sc = replace(sc, n=conf.n or sc.n, size=conf.size or sc.size)
    if conf.rotation and sc.convention != "slice-loc":
        raise SlicecliError("--rotation is the slice-loc preset's offset; the default preset slices along the heading")
    from slicecli.images import read_image

    pano_path = Path(pano_path)
    pano = read_image(pano_path, "panorama")
    if pano.shape[1] != 2 * pano.shape[0]:
        raise SlicecliError(f"panorama is {pano.shape[1]} x {pano.shape[0]}, not 2:1 equirectangular", path=pano_path)
    offsets = count = None
    if depth_path is not None:
        from slicecli.datasets import load_depth

        if not Path(depth_path).is_file():
            raise SlicecliError("depth map not found", path=depth_path)
        depth = load_depth(depth_path, conf.depth_unit_m, pano.shape)
        if depth.shape[:2] != pano.shape[:2]:
            raise SlicecliError(f"depth map is {depth.shape[1]} x {depth.shape[0]}, panorama is "
                                f"{pano.shape[1]} x {pano.shape[0]}", path=depth_path)
        offsets, count = scene_offsets(depth, sc, conf.heading, conf.rotation)
    slices = make_slices(pano, sc, rotation=conf.rotation)
    az = slice_azimuths(sc.n, conf.heading, sc.convention, conf.rotation)
    doc = {"panorama": str(pano_path), "panorama_size": [int(pano.shape[1]), int(pano.shape[0])],
           "preset": conf.preset, "convention": sc.convention, "n": sc.n, "rotation_deg": conf.rotation,
           "heading_deg": conf.heading, "depth": None if depth_path is None else str(depth_path), "slices": []}
    for i in range(sc.n):
        rec = {"index": i, "file": f"{i}.png", "azimuth_deg": float(az[i]), "pitch_deg": sc.pitch,
               "hfov_deg": sc.hfov, "vfov_deg": sc.vfov, "size_px": sc.size}
        if offsets is not None:
            ok = bool(count[i])
            rec["scene_offset_m"] = [float(offsets[i, 0]), float(offsets[i, 1])] if ok else None
            rec["depth_px"] = int(count[i])
        doc["slices"].append(rec)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise SlicecliError("exists and is not a directory", path=out_dir)
    from slicecli.atomic import atomic_dir

    with atomic_dir(out_dir) as tmp:
        for i, img in enumerate(slices):
            if not cv2.imwrite(str(tmp / f"{i}.png"), img):
                raise SlicecliError("cannot write slice image", path=out_dir / f"{i}.png")
        (tmp / "slices.json").write_text(json.dumps(doc, indent=1) + "\n")
    return out_dir / "slices.json"
