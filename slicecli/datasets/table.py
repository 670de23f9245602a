"""Reader for the table layout: any dataset as two CSV tables in one folder.

::

    <root>/<name>/queries.csv    id, pano, lat, lon [, heading, depth, split, tile, x, y]
    <root>/<name>/tiles.csv      id, image, lat, lon, meters_per_pixel
                                 or id, image, tl_lat, tl_lon, br_lat, br_lon [, meters_per_pixel]
    <root>/<name>/dataset.json   optional: {"camera_height_m": 2.5, "depth_unit_m": 0.01}

``--root <root> --city <name>`` reads it like a VIGOR city. Paths in the tables are relative to
the table folder (absolute paths work too).

queries.csv: ``id`` the query id; ``pano`` a north-up equirectangular panorama (2:1);
``lat, lon`` the camera (deg); ``heading`` the azimuth its centre column faces (deg, default 0:
north-aligned, as VIGOR); ``depth`` a per-pixel range map (16-bit PNG at ``depth_unit_m``, a
``.npy`` in metres, or a DReSS-D ``.depthmap.jpg``); ``split`` the row's split name; ``tile`` the
query's positive tile (default: derived); ``x, y`` the camera pixel in ``tile`` (px, SPEC tile
frame; default: from lat/lon through the tile's geography). ``lat, lon`` may be empty on a row
that names its ``tile``: the position is unknown (``slicecli locate``; errors are NaN).

tiles.csv: square north-up tiles of one size ``S`` (px, the first tile's); each with its centre
``lat, lon`` and ``meters_per_pixel``, or its outer corners (top-left of the first pixel,
bottom-right of the last; the centre is their midpoint, m/px the mean of the two axes' scale
unless given). A tile without lat/lon has no geography (only a query naming it can use it).
Geometry: the local projection around the tile centre (:mod:`slicecli.geo`), as VIGOR's.

Positives, as VIGOR defines them on its half-overlapping grid: of the tiles that contain the
camera, the one whose centre is nearest (metres) is the positive, the others (nearest first, at
most three) the semi-positives. On VIGOR's grid the nearest centre is the tile whose central
quarter holds the camera.

Splits: ``--split NAME`` reads the rows whose ``split`` is NAME (``same_area_train`` and
``same_area_test`` also match ``train`` and ``test``); ``all`` and ``cross_area`` every row (a
VIGOR city's cross-area file holds all its panoramas); without a ``split`` column every name
reads every row. A file name in the folder (or a path) is read as a queries table of its own.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from slicecli.datasets.depth import load_depth
from slicecli.errors import SlicecliError

QUERIES, TILES, SETTINGS = "queries.csv", "tiles.csv", "dataset.json"
QUERY_COLUMNS = ("id", "pano", "lat", "lon", "heading", "depth", "split", "tile", "x", "y")
TILE_COLUMNS = ("id", "image", "lat", "lon", "meters_per_pixel", "tl_lat", "tl_lon", "br_lat", "br_lon")
CORNERS = ("tl_lat", "tl_lon", "br_lat", "br_lon")
SETTING_KEYS = {"camera_height_m": 2.5, "depth_unit_m": 0.01}
SPLIT_ALIASES = {"same_area_train": "train", "same_area_test": "test"}
EVERY_ROW = ("all", "cross_area")
MAX_SEMI = 3


def is_table(root) -> bool:
    """True if ``root`` is a table folder or holds one (a folder with ``queries.csv``)."""
    root = Path(root)
    if (root / QUERIES).is_file():
        return True
    return root.is_dir() and any((d / QUERIES).is_file() for d in root.iterdir() if d.is_dir())


# --------------------------------------------------------------------------------------------
# cells


class Row:
    """One CSV row with its file and line, read cell by cell; every error names the file, the
    line and the column."""

    def __init__(self, path, line, header, rec):
        if len(rec) != len(header):
            raise SlicecliError(f"expected {len(header)} fields, got {len(rec)}", path=path, line=line)
        self.path, self.line, self.cells = path, line, dict(zip(header, rec))

    def error(self, col, msg):
        return SlicecliError(f"column {col}: {msg}", path=self.path, line=self.line)

    def text(self, col, required=False) -> str:
        v = self.cells.get(col, "")
        if required and not v:
            raise self.error(col, "empty")
        return v

    def number(self, col, lo=-math.inf, hi=math.inf, required=False):
        """The cell as a float in ``[lo, hi]``; None when empty and not ``required``."""
        v = self.text(col, required)
        if not v:
            return None
        try:
            x = float(v)
        except ValueError:
            raise self.error(col, f"{v!r} is not a number") from None
        if not math.isfinite(x) or not lo <= x <= hi:
            raise self.error(col, f"{v} is out of range [{lo:g}, {hi:g}]")
        return x

    def path_of(self, col, base: Path, required=False):
        v = self.text(col, required)
        if not v:
            return None
        p = Path(v)
        return p if p.is_absolute() else base / p


def read_table(path, kind, required, known):
    """``(header, [Row])`` of a table CSV: its required columns present, no unknown or repeated
    column (one-line errors naming the file and the column)."""
    from slicecli.formats import read_text_table

    header, rows, lines, hline = read_text_table(path, kind=kind)
    for c in header:
        if c not in known:
            raise SlicecliError(f"unknown column {c!r} (known: {', '.join(known)})", path=path, line=hline)
    if len(set(header)) != len(header):
        dup = next(c for c in header if header.count(c) > 1)
        raise SlicecliError(f"column {dup!r} appears twice", path=path, line=hline)
    for c in required:
        if c not in header:
            raise SlicecliError(f"missing column {c!r}", path=path, line=hline)
    return header, rows, lines


# --------------------------------------------------------------------------------------------
# tiles


@dataclass(frozen=True)
class Tile:
    """One row of tiles.csv: id, image path, centre lat/lon (deg; NaN: no geography), metres per
    pixel, and the 1-based line."""

    id: str
    path: Path
    lat: float
    lon: float
    mpp: float
    line: int


@dataclass
class Tiles:
    """tiles.csv read: the tiles in file order, by id, and their size ``S`` (px)."""

    path: Path
    rows: list
    by_id: dict
    size: int

    @property
    def geo(self) -> np.ndarray:
        """Indices of the tiles with geography."""
        return np.array([i for i, t in enumerate(self.rows) if math.isfinite(t.lat)], np.int64)


def tile_size_of(path: Path) -> int:
    """Side (px) of a square tile, from its header."""
    from slicecli.images import header

    if not path.exists():
        raise SlicecliError("tile image not found", path=path)
    w, h, _ = header(path)
    if w != h:
        raise SlicecliError(f"tile is {w} x {h} px, not square", path=path)
    return int(w)


def parse_tile(row: Row, base: Path, size_of) -> Tile:
    """A tiles.csv row -> :class:`Tile`; ``size_of()`` gives the tile size (px) for corners."""
    from slicecli.geo import latlon_to_local

    tid, img = row.text("id", True), row.path_of("image", base, True)
    mpp = row.number("meters_per_pixel", 0.0, math.inf)
    if mpp is not None and mpp <= 0:
        raise row.error("meters_per_pixel", "must be > 0")
    corners = [row.number(c, *((-90, 90) if c.endswith("lat") else (-180, 180))) for c in CORNERS]
    if any(v is not None for v in corners):
        if row.text("lat") or row.text("lon"):
            raise row.error("lat", "give the centre (lat, lon) or the corners, not both")
        if any(v is None for v in corners):
            raise row.error(CORNERS[[v is None for v in corners].index(True)], "empty (give all four corners)")
        tl_lat, tl_lon, br_lat, br_lon = corners
        if not (tl_lat > br_lat and br_lon > tl_lon):
            raise row.error("tl_lat", "the top-left corner must lie north-west of the bottom-right one")
        lat, lon = (tl_lat + br_lat) / 2.0, (tl_lon + br_lon) / 2.0
        if mpp is None:
            east, north = latlon_to_local(np.array([br_lat, tl_lat]), np.array([br_lon, tl_lon]), lat, lon)
            mpp = float((east[0] - east[1]) + (north[1] - north[0])) / (2.0 * size_of())
        return Tile(tid, img, float(lat), float(lon), mpp, row.line)
    lat, lon = row.number("lat", -90, 90), row.number("lon", -180, 180)
    if (lat is None) != (lon is None):
        raise row.error("lon" if lon is None else "lat", "empty (give both lat and lon, or neither)")
    if mpp is None:
        raise row.error("meters_per_pixel", "empty (needed without corner coordinates)")
    return Tile(tid, img, math.nan if lat is None else lat, math.nan if lon is None else lon, mpp, row.line)


def _first_size(rows, lines, header, path, base) -> int:
    for rec, ln in zip(rows, lines):
        p = Row(path, ln, header, rec).path_of("image", base)
        if p is not None and p.exists():
            return tile_size_of(p)
    raise SlicecliError("no tile image found (none of the paths exists)", path=path)


@lru_cache(maxsize=16)
def _read_tiles(path: str, mtime_ns: int, size: int) -> Tiles:
    path = Path(path)
    base = path.parent
    header, rows, lines = read_table(path, "tiles CSV", ("id", "image"), TILE_COLUMNS)
    if not any(c in header for c in ("lat",) + CORNERS) and "meters_per_pixel" not in header:
        raise SlicecliError("missing column 'meters_per_pixel' (or the corners tl_lat, tl_lon, br_lat, br_lon)",
                            path=path)
    S = _first_size(rows, lines, header, path, base)
    out, by_id = [], {}
    for rec, ln in zip(rows, lines):
        t = parse_tile(Row(path, ln, header, rec), base, lambda: S)
        if t.id in by_id:
            raise SlicecliError(f"column id: tile {t.id!r} listed twice (lines {by_id[t.id].line} and {ln})",
                                path=path, line=ln)
        by_id[t.id] = t
        out.append(t)
    if not out:
        raise SlicecliError("no tiles", path=path)
    return Tiles(path, out, by_id, S)


def read_tiles(table_dir) -> Tiles:
    """tiles.csv of ``table_dir``, parsed once per file version (outputs and workers ask per pair)."""
    p = Path(table_dir) / TILES
    try:
        st = p.stat()
    except OSError:
        raise SlicecliError("tiles table not found", path=p) from None
    return _read_tiles(str(p), st.st_mtime_ns, st.st_size)


def read_settings(table_dir) -> dict | None:
    """dataset.json of ``table_dir`` (its keys checked), or None when there is none."""
    from slicecli.config import check_keys

    p = Path(table_dir) / SETTINGS
    if not p.exists():
        return None
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SlicecliError(f"invalid JSON ({exc})", path=p) from None
    if not isinstance(d, dict):
        raise SlicecliError("expected a JSON object", path=p)
    d = check_keys(SETTING_KEYS, d, SETTINGS, path=p)
    for k, v in d.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
            raise SlicecliError(f"{k} must be a number > 0, got {v!r}", path=p)
    return {**SETTING_KEYS, **d}


# --------------------------------------------------------------------------------------------
# queries


def tile_pixel(tile: Tile, lat, lon, S: int):
    """Camera pixel ``(x, y)`` (px, SPEC tile frame) of ``lat, lon`` in ``tile``."""
    from slicecli.geo import latlon_to_tile_pixel

    return latlon_to_tile_pixel(lat, lon, tile.lat, tile.lon, tile.mpp, S)


class Locator:
    """The tiles that contain a camera, nearest centre first (a KD-tree over the tile centres in
    local metres around the tiles' mean; exact containment in each candidate's own frame)."""

    def __init__(self, tiles: Tiles):
        from scipy.spatial import cKDTree

        from slicecli.geo import latlon_to_local

        self.tiles, self.idx = tiles, tiles.geo
        self.tree = None
        if len(self.idx):
            lat = np.array([tiles.rows[i].lat for i in self.idx])
            lon = np.array([tiles.rows[i].lon for i in self.idx])
            self.lat0, self.lon0 = float(lat.mean()), float(lon.mean())
            self.tree = cKDTree(np.stack(latlon_to_local(lat, lon, self.lat0, self.lon0), 1))
            mpp = np.array([tiles.rows[i].mpp for i in self.idx])
            # the half diagonal, and a margin for the local projection's error over a city
            self.radius = float(mpp.max()) * tiles.size * math.sqrt(0.5) * 1.01 + 1.0

    def covering(self, lat: float, lon: float) -> list:
        """``[(tile, x, y, distance m)]`` of the tiles containing ``(lat, lon)``, nearest first
        (ties: file order)."""
        from slicecli.geo import latlon_to_local

        if self.tree is None:
            return []
        S = self.tiles.size
        e, n = latlon_to_local(lat, lon, self.lat0, self.lon0)
        out = []
        for k in sorted(self.tree.query_ball_point([float(e), float(n)], self.radius)):
            t = self.tiles.rows[self.idx[k]]
            x, y = tile_pixel(t, lat, lon, S)
            if 0.0 <= x <= S and 0.0 <= y <= S:
                out.append((t, float(x), float(y), math.hypot(x - S / 2.0, y - S / 2.0) * t.mpp))
        out.sort(key=lambda r: r[3])
        return out

    def nearest_m(self, lat: float, lon: float) -> float:
        from slicecli.geo import latlon_to_local

        e, n = latlon_to_local(lat, lon, self.lat0, self.lon0)
        return float(self.tree.query([float(e), float(n)])[0])


def tile_ref(t: Tile, x: float, y: float, S: int):
    """A :class:`slicecli.datasets.types.TileRef` of tile ``t`` with the camera at ``(x, y)`` px
    (``d0, d1`` as VIGOR's offsets: row = S/2 + d0, col = S/2 - d1)."""
    from slicecli.datasets.types import TileRef

    return TileRef(t.id, t.path, t.lat, t.lon, float(y - S / 2.0), float(S / 2.0 - x), float(x), float(y))


def parse_query(row: Row, base: Path, tiles: Tiles, locator: Locator):
    """A queries.csv row -> ``(fields dict, positive TileRef, semi-positive TileRefs)``."""
    S = tiles.size
    q = {"id": row.text("id", True), "pano": row.text("pano", True), "pano_path": row.path_of("pano", base, True),
         "lat": row.number("lat", -90, 90), "lon": row.number("lon", -180, 180),
         "heading": row.number("heading") or 0.0, "depth": row.path_of("depth", base), "split": row.text("split")}
    if (q["lat"] is None) != (q["lon"] is None):
        raise row.error("lon" if q["lon"] is None else "lat", "empty (give both lat and lon)")
    tid = row.text("tile")
    x, y = row.number("x", 0.0, S), row.number("y", 0.0, S)
    if (x is None) != (y is None):
        raise row.error("y" if y is None else "x", "empty (give both x and y)")
    if x is not None and not tid:
        raise row.error("x", "needs the tile column (the tile the pixel is in)")
    known = q["lat"] is not None
    cover = locator.covering(q["lat"], q["lon"]) if known else []
    if tid:
        if tid not in tiles.by_id:
            raise row.error("tile", f"unknown tile {tid!r} (not in {TILES})")
        t = tiles.by_id[tid]
        if x is None and not known:
            x = y = math.nan  # the camera's position is unknown (slicecli locate): no truth
        elif x is None:
            if not math.isfinite(t.lat):
                raise row.error("x", f"tile {tid!r} has no lat/lon: give the camera pixel x, y")
            x, y = (float(v) for v in tile_pixel(t, q["lat"], q["lon"], S))
        positive = tile_ref(t, x, y, S)
    else:
        if not known:
            raise row.error("lat", "empty (lat/lon or a tile are needed)")
        if not cover:
            near = f"; the nearest tile centre is {locator.nearest_m(q['lat'], q['lon']):.1f} m away" \
                if locator.tree is not None else "; no tile has lat/lon"
            raise row.error("lat", f"no tile of {TILES} contains the camera{near}")
        t, x, y, _ = cover[0]
        positive = tile_ref(t, x, y, S)
    semi = tuple(tile_ref(t, x, y, S) for t, x, y, _ in cover if t.id != positive.name)[:MAX_SEMI]
    return q, positive, semi


def split_source(table_dir: Path, split) -> tuple:
    """``(queries file, split name to filter on or None)`` of ``split`` (see the module doc)."""
    s = str(split)
    if s not in EVERY_ROW and s not in SPLIT_ALIASES and s.endswith(".csv"):
        p = Path(s)
        p = p if (p.is_absolute() or p.exists()) else table_dir / p
        if not p.exists():
            raise SlicecliError("split file not found", path=p)
        return p, None
    return table_dir / QUERIES, (None if s in EVERY_ROW else s)


def read_split(root, city, split="same_area_test", *, skip_bad: bool = False, check_files: bool = True,
               check_images: bool = True):
    """The queries of ``split`` of the table folder ``root/city`` -> :class:`Split` (see the
    module doc). Bad rows raise one-line errors naming the file, line and column; ``skip_bad``
    skips and counts them."""
    from slicecli.datasets.types import CityInfo, Query, Split
    from slicecli.images import image_problem

    table_dir = Path(root) / city
    if not (table_dir / QUERIES).is_file() and not (table_dir / TILES).is_file():
        raise SlicecliError(f"no table folder {city!r} ({QUERIES} and {TILES})", path=table_dir)
    tiles = read_tiles(table_dir)
    settings = read_settings(table_dir)
    path, name = split_source(table_dir, split)
    header, rows, lines = read_table(path, "queries CSV", ("id", "pano"), QUERY_COLUMNS)
    if "tile" not in header and not ("lat" in header and "lon" in header):
        raise SlicecliError("missing column 'lat'/'lon' (or 'tile')", path=path)
    if name is not None and "split" in header:
        want = {name, SPLIT_ALIASES.get(name, name)}
        values = sorted({r[header.index("split")] for r in rows if len(r) == len(header)})
        if not want & set(values):
            raise SlicecliError(f"no query of split {name!r} (the split column holds: {', '.join(values) or 'nothing'})",
                                path=path)
    else:
        want = None
    locator = Locator(tiles)
    info = CityInfo(Path(root), city, tiles.size, float(np.median([t.mpp for t in tiles.rows])),
                    f"{TILES} (per tile; the median shown)", False, settings, 1.0,
                    float((settings or SETTING_KEYS)["depth_unit_m"]), "table")
    res = Split(info=info, path=path, queries=[])
    seen = {}
    for rec, ln in zip(rows, lines):
        kind = "malformed_lines"
        try:
            row = Row(path, ln, header, rec)
            if want is not None and row.text("split") not in want:
                continue
            q, pos, semi = parse_query(row, table_dir, tiles, locator)
            if q["id"] in seen:
                raise row.error("id", f"query {q['id']!r} listed twice (lines {seen[q['id']]} and {ln})")
            if check_files:
                for col, p, missing in (("pano", q["pano_path"], "missing_panoramas"),
                                        ("tile", pos.path, "missing_tiles"), ("depth", q["depth"], "bad_images")):
                    if p is None:
                        continue
                    why = image_problem(p) if (check_images and p.suffix.lower() != ".npy") else \
                        (None if p.exists() else "missing")
                    if why:
                        kind = missing if why == "missing" else "bad_images"
                        raise row.error(col, f"{p}: {'not found' if why == 'missing' else why}")
        except SlicecliError as exc:
            if not skip_bad:
                raise
            setattr(res, kind, getattr(res, kind) + 1)
            res.skipped.append((ln, exc.message))
            continue
        seen[q["id"]] = ln
        lat = math.nan if q["lat"] is None else q["lat"]
        lon = math.nan if q["lon"] is None else q["lon"]
        res.queries.append(Query(q["id"], q["pano"], q["pano_path"], lat, lon, pos, semi, q["depth"],
                                 float(q["heading"]), ln, (0.0, 0.0), None, tiles.by_id[pos.name].mpp))
    return res


def list_tiles(root, city):
    """Every tile of tiles.csv: ``(ids, paths, centre lat, centre lon)`` (deg; NaN: none)."""
    t = read_tiles(Path(root) / city)
    return ([r.id for r in t.rows], [r.path for r in t.rows], np.array([r.lat for r in t.rows]),
            np.array([r.lon for r in t.rows]))


class TableLayout:
    """The table layout's geometry: every tile its own centre and m/px (tiles.csv), north-up,
    the local projection around the centre (SPEC tile frame: x east, y south, centre ``S/2``)."""

    name = "table"
    positive_half = None  # the positive is the nearest centre: a square only on VIGOR's grid

    def read_split(self, root, city, split="same_area_test", **kw):
        return read_split(root, city, split, **kw)

    def list_tiles(self, root, city):
        return list_tiles(root, city)

    @staticmethod
    def tile(info, ref_id: str) -> Tile:
        t = read_tiles(info.city_dir).by_id.get(ref_id)
        if t is None:
            raise SlicecliError(f"unknown tile {ref_id!r}", path=info.city_dir / TILES)
        return t

    def tile_meters_per_pixel(self, info, ref_ids) -> list:
        """Metres per pixel of each tile ``ref_ids`` (m/px): its own, from tiles.csv."""
        by_id = read_tiles(info.city_dir).by_id
        return [by_id[i].mpp for i in ref_ids]

    def tile_path(self, info, ref_id: str) -> Path:
        """The image of tile ``ref_id`` (a path that does not exist for an unknown id)."""
        t = read_tiles(info.city_dir).by_id.get(ref_id)
        return t.path if t is not None else info.city_dir / TILES / ref_id

    def pair_meters_per_pixel(self, info, query, ref_id: str) -> float:
        """Metres per pixel of the pair ``(query, ref_id)``: the tile's own."""
        return self.tile(info, ref_id).mpp

    def camera_pixel(self, info, query, ref_id: str, tile_path) -> tuple:
        """Camera pixel ``(x, y)`` (px) of ``query`` in tile ``ref_id``: the positive's and the
        semi-positives' as read, else from the camera's lat/lon (NaN without geography)."""
        tref = next((t for t in query.tiles if t.name == ref_id), None)
        if tref is not None:
            return tref.x, tref.y
        x, y = tile_pixel(self.tile(info, ref_id), query.lat, query.lon, info.tile_size)
        return float(x), float(y)

    def pixel_latlon(self, info, ref_id: str, x: float, y: float, *, mpp=None, tile_shift=(0.0, 0.0)):
        """``(lat, lon)`` (deg) of pixel ``(x, y)`` of tile ``ref_id``: the local projection around
        its centre at its own m/px (NaN for a tile without geography; ``mpp``, ``tile_shift``:
        not used)."""
        from slicecli.geo import local_to_latlon

        t, S = self.tile(info, ref_id), info.tile_size
        lat, lon = local_to_latlon((x - S / 2) * t.mpp, (S / 2 - y) * t.mpp, t.lat, t.lon)
        return float(lat), float(lon)

    def tile_centres(self, ref_ids, *, root, city, tile_size=None):
        """``(lat, lon)``, each ``(N,)`` deg, of the centres of tiles ``ref_ids`` (tiles.csv of
        ``root/city``)."""
        by_id = read_tiles(Path(root) / city).by_id
        missing = next((n for n in ref_ids if n not in by_id), None)
        if missing is not None:
            raise SlicecliError(f"unknown tile {missing!r}", path=Path(root) / city / TILES)
        out = np.array([(by_id[n].lat, by_id[n].lon) for n in ref_ids], float).reshape(-1, 2)
        return out[:, 0], out[:, 1]

    def scene_points(self, info, *, depth_path, pano, rotation: float, slicing, heading: float, camera_xy,
                     mpp: float, **_):
        """Per-slice scene-point truth ``(n, 2)`` (tile px): the depth map back-projected from
        the camera pixel, as on VIGOR (:func:`slicecli.datasets.vigor.depth_scene_points`)."""
        from slicecli.datasets.vigor import depth_scene_points

        depth = load_depth(depth_path, info.depth_unit_m, pano.shape)
        return depth_scene_points(depth, pano.shape, rotation, slicing, camera_xy, mpp, heading, info.tile_size,
                                  depth_path)


LAYOUT = TableLayout()
