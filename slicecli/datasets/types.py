"""The types every dataset layout reads into and every stage reads: :class:`Split` of
:class:`Query` with their :class:`TileRef` tiles, and the city's :class:`CityInfo` (the same for
the VIGOR and the DReSS-D layout); :func:`read_lines`, the text-file reader of split files; and
:func:`square_distance`, the tile-frame measure of a layout's positive square.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError


@dataclass(frozen=True)
class TileRef:
    """One tile of a query: file name and path, centre lat/lon (deg), the split file's offsets
    ``d0, d1`` (px of the stored tile) and the camera pixel ``x, y`` they give (px)."""

    name: str
    path: Path
    lat: float
    lon: float
    d0: float
    d1: float
    x: float
    y: float


@dataclass(frozen=True)
class Query:
    """One panorama of a split.

    ``query_id`` is the panoid; ``pano`` the file name; ``lat, lon`` the camera (deg) from the name;
    ``positive`` the tile whose central quarter holds the camera, ``semi_positives`` the other
    three; ``gt_x, gt_y`` the camera pixel in the positive (px); ``depth_path`` the per-pixel range
    map if the dataset has one (see :func:`load_depth`); ``heading_deg`` the panorama's heading
    (VIGOR panoramas are north-aligned: 0); ``line`` the 1-based line in the split file.
    """

    query_id: str
    pano: str
    pano_path: Path
    lat: float
    lon: float
    positive: TileRef
    semi_positives: tuple
    depth_path: Path | None
    heading_deg: float
    line: int
    # DReSS-D (slicecli.datasets.dress): the experiment's translation of the tile (raw px; the
    # camera then sits at the tile centre + shift), its orientation-noise draw o_rand (the
    # rotation is o_rand * rotation_noise) and the tile's own metres per pixel
    tile_shift: tuple = (0.0, 0.0)
    o_rand: float | None = None
    meters_per_pixel: float | None = None

    @property
    def gt_x(self) -> float:
        return self.positive.x

    @property
    def gt_y(self) -> float:
        return self.positive.y

    @property
    def tiles(self) -> tuple:
        """(positive, *semi_positives)."""
        return (self.positive,) + tuple(self.semi_positives)


@dataclass
class CityInfo:
    """Per-city facts: tile size (px), metres per pixel (and where that number came from),
    the synthetic ``meta.json`` if any, and the depth encoding."""

    root: Path
    city: str
    tile_size: int
    meters_per_pixel: float
    mpp_source: str
    synthetic: bool
    meta: dict | None = None
    offset_scale: float = 1.0  # stored px per split-file px (real tiles resized from 640)
    depth_unit_m: float = 0.01
    layout: str = "vigor"  # vigor | dress-d

    @property
    def city_dir(self) -> Path:
        return self.root / self.city

    @property
    def tile_dir(self) -> Path:
        """Where a reference id (tile name) is found: ``satellite/<name>`` (VIGOR) or
        ``sat_img/<flag>/satellite.jpg`` with the id ``<flag>/satellite.jpg`` (DReSS-D)."""
        return self.city_dir / ("sat_img" if self.layout == "dress-d" else "satellite")


@dataclass
class Split:
    """A parsed split file: the queries, the lines skipped (with ``skip_bad``) and file counts."""

    info: CityInfo
    path: Path
    queries: list
    skipped: list = field(default_factory=list)  # (line, reason)
    missing_panoramas: int = 0
    missing_tiles: int = 0
    bad_images: int = 0
    malformed_lines: int = 0

    def __len__(self):
        return len(self.queries)

    def __iter__(self):
        return iter(self.queries)

    @property
    def tile_size(self) -> int:
        return self.info.tile_size

    @property
    def meters_per_pixel(self) -> float:
        return self.info.meters_per_pixel


class SplitFileMissing(SlicecliError):
    """A split file that does not exist (a tree may lack a split: ``dataset convert`` skips it,
    by this type, not by the message's words)."""


def read_lines(path: Path) -> list:
    """The lines of a split or list file (UTF-8, optional BOM; CRLF, LF and a missing final
    newline alike); a missing file (:class:`SplitFileMissing`), a folder or non-UTF-8 bytes raise
    one-line errors."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SplitFileMissing("split file not found", path=path) from None
    except IsADirectoryError:
        raise SlicecliError("split file is a directory", path=path) from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise SlicecliError("not UTF-8 text", path=path, line=line) from None
    return text.splitlines()  # handles CRLF, LF and a missing final newline


#: Half the side of VIGOR's positive square, tile units: the positive is the tile whose central
#: quarter (S/2 x S/2 around the centre) holds the camera (SPEC 5.1; the grid's stride is S/2, so
#: every camera lies in exactly one tile's central quarter).
CENTRAL_QUARTER_HALF = 0.25


def square_distance(x, y, tile_size):
    """L-infinity distance (px) of the point ``(x, y)`` (px, SPEC tile frame) from the centre of
    its ``tile_size``-px tile, ``max(|x - S/2|, |y - S/2|)`` (arrays broadcast; NaN stays NaN). The
    point lies in the square of half side ``h`` tile units about the centre iff this is
    ``<= h * S``."""
    s = np.asarray(tile_size, float)
    return np.maximum(np.abs(np.asarray(x, float) - s / 2.0), np.abs(np.asarray(y, float) - s / 2.0))


def shift_tile(tile, sx: float, sy: float):
    """The public evaluation's translation of a tile by ``(sx, sy)`` px (PIL affine, bilinear, the
    uncovered border black): a point at ``p`` moves to ``p + (sx, sy)``. tile: (S, S, 3) uint8 BGR."""
    from PIL import Image

    img = Image.fromarray(np.ascontiguousarray(tile[..., ::-1]))
    img = img.transform(img.size, Image.AFFINE, (1, 0, -float(sx), 0, 1, -float(sy)), resample=Image.BILINEAR)
    return np.ascontiguousarray(np.asarray(img)[..., ::-1])


def evaluated_tile(tile, tile_shift):
    """The tile as the estimator sees it for a query: shifted by the query's ``tile_shift`` (px;
    DReSS-D's evaluation protocol, :func:`shift_tile`), unchanged where it is zero (VIGOR)."""
    return shift_tile(tile, *tile_shift) if any(tile_shift or ()) else tile


class TileFolderLayout:
    """What the VIGOR and DReSS-D layouts share (a base of their layout objects): a tile's image
    is ``ref_id`` under the city's tile folder (:attr:`CityInfo.tile_dir`; VIGOR
    ``satellite/<name>.png``, DReSS-D ``sat_img/<flag>/satellite.jpg``), and a pair's metres per
    pixel are its query's (VIGOR: the city's, one for all tiles; DReSS-D: the query's own tile's,
    the public code's one value per city)."""

    def tile_path(self, info: CityInfo, ref_id: str) -> Path:
        """The image of tile ``ref_id``: ``ref_id`` under the city's tile folder."""
        return info.tile_dir / ref_id

    def pair_meters_per_pixel(self, info: CityInfo, query: Query, ref_id: str):
        """Metres per pixel of the pair ``(query, ref_id)``: the query's (m/px)."""
        return query.meters_per_pixel

    def tile_meters_per_pixel(self, info: CityInfo, ref_ids) -> list:
        """Metres per pixel of each tile ``ref_ids`` (m/px): the city's, one for all (DReSS-D's
        tiles differ from it by UTM's scale factor only, < 1e-3 relative)."""
        return [float(info.meters_per_pixel)] * len(ref_ids)
