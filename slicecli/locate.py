"""Stage: locate -- one (panorama, tile) pair from loose files, localized exactly as
``localize`` localizes a pair of a dataset.

The pair becomes a one-row table dataset (:mod:`slicecli.datasets.table`: the user's files by
absolute path, nothing copied) under ``OUT/dataset/locate/``, and :func:`slicecli.localize.run`
localizes it: the same worker, estimator, OSA-CVL and outputs. There is no simulated orientation
noise (``rotation_noise = 0``): the panorama is used as it is, its centre column facing
``heading_prior`` (deg, default 0: north-aligned), and the estimator searches the camera heading
within ``+- heading_window`` deg of it (default 180, every heading, without a prior; 45 with
one). ``camera`` (lat, lon), when known, is the truth the errors are measured against;
without it the truth columns are NaN.

Writes ``OUT/locate-<estimator>.csv`` with every sidecar of ``localize`` (``.slices``,
``.poses``, ``.single``, ``.meta.json``, ``.journal.jsonl``) and the ``show`` figure
``OUT/locate-<estimator>.png``; without ``OUT`` into a temporary folder that is removed.
"""

from __future__ import annotations

import csv
import io
import json
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from slicecli.errors import SlicecliError
from slicecli.localize.conf import ImageLocalizeConf

CITY = "locate"
WINDOW_WITH_PRIOR = 45.0
WINDOW_WITHOUT_PRIOR = 180.0
#: LOC.csv columns read as numbers (the rest are text, or flags: ``accepted``, ``positive``).
INT_COLUMNS = ("n_inliers", "rank")
TEXT_COLUMNS = ("query_id", "ref_id", "inliers")
FLAG_COLUMNS = ("accepted", "positive")
TRUTH_COLUMNS = ("gt_x", "gt_y", "gt_heading", "loc_err_m", "ori_err_deg")


@dataclass
class LocateConf:
    """Settings of one loose pair (units: m/px, deg, m).

    localize:         the localization settings (estimator, slices, OSA-CVL, ...); its
                      orientation noise and heading margin are set from the fields below
    meters_per_pixel: the tile's scale (None: from ``tile_corners``)
    tile_center:      (lat, lon) of the tile centre, or tile_corners (tl_lat, tl_lon, br_lat,
                      br_lon) of its outer corners; neither: no geography (no lat/lon out)
    heading_prior:    azimuth the panorama's centre column faces (None: 0, north-aligned)
    heading_window:   +- deg searched around it (None: 45 with a prior, 180 without)
    camera:           (lat, lon) of the camera when known (the truth errors are measured to)
    camera_height_m, depth_unit_m: the camera above the ground; a 16-bit depth PNG's unit
    """

    localize: ImageLocalizeConf = field(default_factory=ImageLocalizeConf)
    meters_per_pixel: float | None = None
    tile_center: tuple | None = None
    tile_corners: tuple | None = None
    heading_prior: float | None = None
    heading_window: float | None = None
    camera: tuple | None = None
    camera_height_m: float = 2.5
    depth_unit_m: float = 0.01

    def check(self) -> "LocateConf":
        """One-line errors for impossible settings; returns self."""
        def finite(v, what):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise SlicecliError(f"{what} must be a finite number, got {v!r}")

        def latlon(v, what, n=2):
            if v is None:
                return
            if len(v) != n:
                raise SlicecliError(f"{what}: expected {n} numbers, got {len(v)}")
            for k, x in enumerate(v):
                finite(x, what)
                if not (-90 <= x <= 90 if k % 2 == 0 else -180 <= x <= 180):
                    raise SlicecliError(f"{what}: {'latitude' if k % 2 == 0 else 'longitude'} {x} out of range")

        if self.tile_center is not None and self.tile_corners is not None:
            raise SlicecliError("give the tile's centre or its corners, not both")
        latlon(self.tile_center, "tile centre")
        latlon(self.tile_corners, "tile corners", 4)
        latlon(self.camera, "camera")
        if self.meters_per_pixel is None and self.tile_corners is None:
            raise SlicecliError("give the tile's metres per pixel (--mpp), or its corners")
        if self.meters_per_pixel is not None:
            finite(self.meters_per_pixel, "metres per pixel")
            if self.meters_per_pixel <= 0:
                raise SlicecliError(f"metres per pixel must be > 0, got {self.meters_per_pixel}")
        if self.camera is not None and self.tile_center is None and self.tile_corners is None:
            raise SlicecliError("a camera lat/lon needs the tile's geography (its centre or corners)")
        if self.heading_prior is not None:
            finite(self.heading_prior, "heading prior")
        if self.heading_window is not None:
            finite(self.heading_window, "heading window")
            if not 0 <= self.heading_window <= 180:
                raise SlicecliError(f"heading window must lie in [0, 180] deg, got {self.heading_window}")
        for v, what in ((self.camera_height_m, "camera height"), (self.depth_unit_m, "depth unit")):
            finite(v, what)
            if v <= 0:
                raise SlicecliError(f"{what} must be > 0, got {v}")
        return self

    @property
    def window(self) -> float:
        if self.heading_window is not None:
            return float(self.heading_window)
        return WINDOW_WITHOUT_PRIOR if self.heading_prior is None else WINDOW_WITH_PRIOR

    def pair_conf(self) -> ImageLocalizeConf:
        """The localization settings of the pair: no simulated noise, the window as the margin."""
        return self.localize.replace(rotation_noise=0.0, heading_margin=self.window, camera_height_m=None,
                                     layout="table", resume=False, limit=None, rerank=False, filter=False,
                                     skip_bad=False)


@dataclass
class LocateInputs:
    """The loose files: an equirectangular panorama, an aerial tile, an optional depth map."""

    pano: Path
    tile: Path
    depth: Path | None = None


def _csv(header, row) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerow(row)
    return buf.getvalue()


def write_pair_table(conf: LocateConf, inputs: LocateInputs, folder: Path) -> tuple:
    """The one-row table dataset of the pair in ``folder``; returns ``(query id, tile id)``."""
    from slicecli.formats import float_text

    def num(v):
        return "" if v is None else float_text(v)

    for p, what in ((inputs.pano, "panorama"), (inputs.tile, "tile"), (inputs.depth, "depth map")):
        if p is not None and not Path(p).is_file():
            raise SlicecliError(f"{what} not found", path=p)
    qid, tid = Path(inputs.pano).stem, Path(inputs.tile).name
    folder.mkdir(parents=True, exist_ok=True)
    cam = conf.camera or (None, None)
    (folder / "queries.csv").write_text(_csv(
        ["id", "pano", "lat", "lon", "heading", "depth", "tile"],
        [qid, str(Path(inputs.pano).resolve()), num(cam[0]), num(cam[1]), num(conf.heading_prior or 0.0),
         str(Path(inputs.depth).resolve()) if inputs.depth else "", tid]), encoding="utf-8")
    if conf.tile_corners is not None:
        tiles = _csv(["id", "image", "tl_lat", "tl_lon", "br_lat", "br_lon", "meters_per_pixel"],
                     [tid, str(Path(inputs.tile).resolve())] + [num(v) for v in conf.tile_corners]
                     + [num(conf.meters_per_pixel)])
    else:
        c = conf.tile_center or (None, None)
        tiles = _csv(["id", "image", "lat", "lon", "meters_per_pixel"],
                     [tid, str(Path(inputs.tile).resolve()), num(c[0]), num(c[1]), num(conf.meters_per_pixel)])
    (folder / "tiles.csv").write_text(tiles, encoding="utf-8")
    (folder / "dataset.json").write_text(json.dumps({"camera_height_m": conf.camera_height_m,
                                                     "depth_unit_m": conf.depth_unit_m}) + "\n", encoding="utf-8")
    return qid, tid


def typed_row(row: dict, *, truth: bool) -> dict:
    """A LOC.csv row (text) with numbers as floats / ints, flags as bools, non-finite numbers
    and empty cells as None (JSON has no NaN); without ``truth`` the truth columns are None."""
    out = {}
    for k, v in row.items():
        if k in TEXT_COLUMNS:
            out[k] = v
        elif k in FLAG_COLUMNS:
            out[k] = v.lower() == "true"
        elif v == "" or (k in TRUTH_COLUMNS and not truth):
            out[k] = None
        elif k in INT_COLUMNS:
            out[k] = int(v)
        else:
            x = float(v)
            out[k] = x if math.isfinite(x) else None
    return out


def run(conf: LocateConf, inputs: LocateInputs, out=None, *, figure: bool = True) -> dict:
    """Localize the pair (see the module doc): ``{"row": LOC.csv's row (text), "json": the same
    typed, "east_m"/"north_m" of the camera from the tile centre (m, x east, y north), "loc":
    LOC.csv or None without ``out``, "figure": the PNG or None, "tile_size": px,
    "meters_per_pixel": m/px}``."""
    conf.check()
    if out is None:
        with tempfile.TemporaryDirectory(prefix="slicecli-locate-") as tmp:
            res = _run(conf, inputs, Path(tmp), figure=False)
            return {**res, "loc": None, "figure": None}
    return _run(conf, inputs, Path(out), figure=figure)


def _run(conf: LocateConf, inputs: LocateInputs, out: Path, *, figure: bool) -> dict:
    from slicecli.localize import run as localize_run

    pconf = conf.pair_conf()
    qid, _ = write_pair_table(conf, inputs, out / "dataset" / CITY)
    loc = out / f"locate-{pconf.estimator}.csv"
    res = localize_run(pconf, out / "dataset", CITY, "all", loc, progress=False)
    with open(res["loc"], newline="", encoding="utf-8") as fh:
        row = next(csv.DictReader(fh))
    meta = json.loads(Path(res["meta"]).read_text())
    S = int(meta["tile_size"])
    from slicecli.datasets.table import read_tiles

    mpp = read_tiles(out / "dataset" / CITY).by_id[row["ref_id"]].mpp
    fig = None
    if figure:
        from slicecli.show import main as show_main

        fig = show_main({}, res["loc"], qid, loc.with_suffix(".png"))
    typed = typed_row(row, truth=conf.camera is not None)
    east = (float(row["x"]) - S / 2.0) * mpp
    north = (S / 2.0 - float(row["y"])) * mpp
    return {"row": row, "json": {**typed, "east_m": east if math.isfinite(east) else None,
                                 "north_m": north if math.isfinite(north) else None},
            "east_m": east, "north_m": north, "loc": res["loc"], "figure": fig, "tile_size": S,
            "meters_per_pixel": mpp, "geography": conf.tile_center is not None or conf.tile_corners is not None,
            "slices": pconf.slicing.n, "tau": pconf.osa.tau}


def main(conf: LocateConf, inputs: LocateInputs, out) -> Path:
    """Localize the pair into the folder ``out``; returns the path of its LOC.csv."""
    return run(conf, inputs, out)["loc"]
