"""Reader for the VIGOR layout (SPEC 5.1): the real dataset and the synthetic cities of
:mod:`slicecli.synth` alike.

::

    <root>/<City>/panorama/<panoid>,<lat>,<lon>,.jpg
    <root>/<City>/satellite/satellite_<lat>_<lon>.png
    <root>/<City>/depth/<panoid>.png | .npy                 (synthetic / DReSS-D style; optional)
    <root>/<City>/meta.json                                 (synthetic only)
    <root>/splits/<City>/satellite_list.txt
    <root>/splits/<City>/same_area_balanced_{train,test}.txt
    <root>/splits/<City>/pano_label_balanced.txt            (cross-area)

A split line has 13 whitespace-separated tokens: the panorama name, then four ``sat d0 d1``
groups (positive first, then three semi-positives); the camera is at pixel
``x = S/2 - d1, y = S/2 + d0`` of tile ``sat`` (SPEC tile frame). Files may be CRLF or LF, with or
without a final newline.

Metres per pixel: real cities from SPEC's table (at 640 px), synthetic cities from their
``meta.json``. Real split offsets are in pixels of the 640 px tile; if the stored tiles have another
size, offsets and metres per pixel are rescaled to the stored size.

Main entry: :func:`read_split` -> :class:`Split` of :class:`Query`.
"""

from __future__ import annotations

import json
import math
from functools import lru_cache
from pathlib import Path

import numpy as np

from slicecli.cache import LRU, digest, freeze
from slicecli.datasets.types import CENTRAL_QUARTER_HALF, CityInfo, Query, Split, TileFolderLayout, TileRef, read_lines
from slicecli.errors import SlicecliError
from slicecli.geo import latlon_to_tile_pixel

#: Metres per pixel of the real VIGOR tiles at 640 px (SPEC 5.1, as used by CCVPE).
REAL_METERS_PER_PIXEL = {"NewYork": 0.113248, "Seattle": 0.100817, "SanFrancisco": 0.118141,
                         "Chicago": 0.111262}
REAL_TILE_SIZE = 640
#: VIGOR's cross-area setting: train on two cities, test on the two others.
CROSS_AREA = {"train": ("NewYork", "Seattle"), "test": ("SanFrancisco", "Chicago")}
SPLIT_FILES = {
    "same_area_train": "same_area_balanced_train.txt",
    "same_area_test": "same_area_balanced_test.txt",
    "cross_area": "pano_label_balanced.txt",
}


# --------------------------------------------------------------------------------------------
# names

def _float(tok, what, path, line):
    try:
        v = float(tok)
    except ValueError:
        raise SlicecliError(f"{what} {tok!r} is not a number", path=path, line=line) from None
    if not math.isfinite(v):
        raise SlicecliError(f"{what} {tok!r} is not finite", path=path, line=line)
    return v


def parse_pano_name(name: str, *, path=None, line=None):
    """``'<panoid>,<lat>,<lon>,.jpg'`` -> ``(panoid, lat, lon)``."""
    parts = name.split(",")
    if len(parts) != 4 or parts[3] != ".jpg" or not parts[0]:
        raise SlicecliError(f"panorama name {name!r} is not '<panoid>,<lat>,<lon>,.jpg'", path=path,
                            line=line)
    lat = _float(parts[1], "panorama latitude", path, line)
    lon = _float(parts[2], "panorama longitude", path, line)
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise SlicecliError(f"panorama lat/lon out of range in {name!r}", path=path, line=line)
    return parts[0], lat, lon


def parse_tile_name(name: str, *, path=None, line=None):
    """``'satellite_<lat>_<lon>.png'`` -> ``(lat, lon)`` of the tile centre."""
    if not (name.startswith("satellite_") and name.endswith(".png")):
        raise SlicecliError(f"tile name {name!r} is not 'satellite_<lat>_<lon>.png'", path=path, line=line)
    parts = name[len("satellite_"):-len(".png")].split("_")
    if len(parts) != 2:
        raise SlicecliError(f"tile name {name!r} is not 'satellite_<lat>_<lon>.png'", path=path, line=line)
    lat = _float(parts[0], "tile latitude", path, line)
    lon = _float(parts[1], "tile longitude", path, line)
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise SlicecliError(f"tile lat/lon out of range in {name!r}", path=path, line=line)
    return lat, lon


def parse_split_line(text: str, *, path=None, line=None):
    """A 13-token split line -> ``(pano_name, [(tile_name, d0, d1)] * 4)``."""
    tok = text.split()
    if len(tok) != 13:
        raise SlicecliError(f"expected 13 whitespace-separated tokens, got {len(tok)}", path=path,
                            line=line)
    groups = []
    for g in range(4):
        sat, d0, d1 = tok[1 + 3 * g: 4 + 3 * g]
        groups.append((sat, _float(d0, "offset d0", path, line), _float(d1, "offset d1", path, line)))
    return tok[0], groups


# --------------------------------------------------------------------------------------------
# files

from slicecli.images import image_problem, png_size as _png_size  # noqa: E402,F401 (re-exported)


def read_meta(root, city) -> dict | None:
    """The synthetic city's ``meta.json``, or None if there is none (real VIGOR)."""
    p = Path(root) / city / "meta.json"
    if not p.exists():
        return None
    try:
        meta = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise SlicecliError(f"invalid JSON: {exc.msg}", path=p, line=exc.lineno) from None
    for k in ("meters_per_pixel", "tile_size"):
        if k not in meta:
            raise SlicecliError(f"meta.json lacks {k!r}", path=p)
    return meta


def city_info(root, city) -> CityInfo:
    """Tile size and metres per pixel of ``city``: from meta.json (synthetic) or SPEC (real)."""
    root = Path(root)
    if not (root / city).is_dir():
        raise SlicecliError(f"no city directory {city!r} under the dataset root", path=root / city)
    meta = read_meta(root, city)
    if meta is not None:
        depth = meta.get("depth", {})
        return CityInfo(root, city, int(meta["tile_size"]), float(meta["meters_per_pixel"]),
                        "meta.json", True, meta, 1.0, float(depth.get("unit_m", 0.01)))
    if city not in REAL_METERS_PER_PIXEL:
        raise SlicecliError(f"city {city!r} is neither a real VIGOR city ({', '.join(REAL_METERS_PER_PIXEL)}) "
                            "nor has a meta.json", path=root / city)
    size = REAL_TILE_SIZE
    sat = root / city / "satellite"
    first = next(iter(sorted(sat.glob("satellite_*.png"))), None) if sat.is_dir() else None
    if first is not None and (wh := _png_size(first)) is not None:
        size = wh[0]
    scale = size / REAL_TILE_SIZE
    return CityInfo(root, city, size, REAL_METERS_PER_PIXEL[city] / scale,
                    f"SPEC 5.1 table ({REAL_METERS_PER_PIXEL[city]} m/px at 640 px)", False, None, scale)


def split_path(root, city, split) -> Path:
    """Resolve ``split``: a name in :data:`SPLIT_FILES`, a file name under ``splits/<City>/``, or a path."""
    root = Path(root)
    if split in SPLIT_FILES:
        return root / "splits" / city / SPLIT_FILES[split]
    p = Path(split)
    if p.exists() or p.is_absolute() or len(p.parts) > 1:
        return p
    return root / "splits" / city / p


def read_satellite_list(root, city) -> list:
    """Tile file names of ``splits/<City>/satellite_list.txt`` (CRLF or LF)."""
    p = Path(root) / "splits" / city / "satellite_list.txt"
    if not p.exists():
        raise SlicecliError("satellite list not found", path=p)
    return [t.strip() for t in read_lines(p) if t.strip()]


def read_split(root, city, split="same_area_test", *, skip_bad: bool = False,
               check_files: bool = True, check_images: bool = True) -> Split:
    """Parse one split file of ``city`` into queries with their tiles and camera pixels.

    ``split``: ``same_area_train`` | ``same_area_test`` | ``cross_area`` or a path. Bad lines
    (malformed, camera outside its tile, missing or truncated files when ``check_files`` /
    ``check_images``) raise :class:`SlicecliError` naming the split file and line; with
    ``skip_bad`` they are skipped and counted instead.
    """
    root = Path(root)
    info = city_info(root, city)
    path = split_path(root, city, split)
    lines = read_lines(path)
    S = info.tile_size
    city_dir = root / city
    res = Split(info=info, path=path, queries=[])
    file_state: dict = {}

    def problem(p: Path):
        if p not in file_state:
            file_state[p] = (image_problem(p) if check_images else (None if p.exists() else "missing"))
        return file_state[p]

    for no, text in enumerate(lines, start=1):
        if not text.strip():
            continue
        try:
            pano, groups = parse_split_line(text, path=path, line=no)
            panoid, lat, lon = parse_pano_name(pano, path=path, line=no)
            tiles = []
            for sat, d0, d1 in groups:
                tlat, tlon = parse_tile_name(sat, path=path, line=no)
                d0s, d1s = d0 * info.offset_scale, d1 * info.offset_scale
                x, y = S / 2 - d1s, S / 2 + d0s
                if not (-1.0 <= x <= S + 1.0 and -1.0 <= y <= S + 1.0):
                    raise SlicecliError(f"camera pixel ({x:.1f}, {y:.1f}) from offsets of {sat} lies "
                                        f"outside the {S} px tile", path=path, line=no)
                tiles.append(TileRef(sat, city_dir / "satellite" / sat, tlat, tlon, d0s, d1s, x, y))
            pano_path = city_dir / "panorama" / pano
            if check_files:
                why = problem(pano_path)
                if why:
                    kind = "missing_panoramas" if why == "missing" else "bad_images"
                    raise _FileError(kind, f"panorama {pano_path}: {why}", path=path, line=no)
                for t in tiles:
                    why = problem(t.path)
                    if why:
                        kind = "missing_tiles" if why == "missing" else "bad_images"
                        raise _FileError(kind, f"tile {t.path}: {why}", path=path, line=no)
        except _FileError as exc:
            if not skip_bad:
                raise SlicecliError(exc.message, path=path, line=no) from None
            setattr(res, exc.kind, getattr(res, exc.kind) + 1)
            res.skipped.append((no, exc.message))
            continue
        except SlicecliError as exc:
            if not skip_bad:
                raise
            res.malformed_lines += 1
            res.skipped.append((no, exc.message))
            continue
        depth = None
        for ext in (".png", ".npy"):
            if (city_dir / "depth" / f"{panoid}{ext}").exists():
                depth = city_dir / "depth" / f"{panoid}{ext}"
                break
        heading = float(info.meta.get("heading_deg", 0.0)) if info.meta else 0.0
        res.queries.append(Query(panoid, pano, pano_path, lat, lon, tiles[0], tuple(tiles[1:]), depth,
                                 heading, no))
    return res


class _FileError(SlicecliError):
    def __init__(self, kind, message, **kw):
        super().__init__(message, **kw)
        self.kind = kind
        self.message = message


def camera_pixel_from_latlon(query: Query, tile: TileRef, info: CityInfo):
    """Camera pixel ``(x, y)`` in ``tile`` computed from the lat/lon in the file names (px).

    Independent of the split file's offsets; for a consistent dataset the two agree to ~1 px
    (real VIGOR: the names' 6-decimal lat/lon are ~0.1 m).
    """
    return latlon_to_tile_pixel(query.lat, query.lon, tile.lat, tile.lon, info.meters_per_pixel,
                                info.tile_size)


def load_depth(path, unit_m: float = 0.01) -> np.ndarray:
    """(H, W) float32 range along each viewing ray, metres; 0 = no depth (sky).

    ``.png``: 16-bit, value * ``unit_m`` (synthetic cities: centimetres, ``meta.json['depth']``);
    ``.npy``: float32 metres, where non-finite values are also mapped to 0.
    """
    path = Path(path)
    if path.suffix == ".npy":
        from slicecli.formats import load_npy

        d = load_npy(path, "depth map")
        if d.ndim != 2 or not np.issubdtype(d.dtype, np.number):
            raise SlicecliError(f"depth map must be a 2-D numeric array, got {d.dtype} {d.shape}", path=path)
        d = d.astype(np.float32)
        d[~np.isfinite(d)] = 0
        return d
    from slicecli.images import read_image

    return read_image(path, "depth map", depth=True).astype(np.float32) * np.float32(unit_m)


#: decoded depth maps a process keeps: a worker's chunks hold whole queries (bev, bev-net,
#: slice-loc), and a query's 1024 x 512 16-bit map was decoded again for each candidate tile
DEPTH_CACHE = 2


def cached_depth(path, unit_m: float = 0.01) -> np.ndarray:
    """:func:`load_depth` through a small LRU keyed by the file's path, size and modification
    time (a rewritten file is read again); the array is read-only (callers roll copies)."""
    import os

    st = os.stat(path)
    return _decoded_depth(str(path), float(unit_m), st.st_mtime_ns, st.st_size)


@lru_cache(maxsize=DEPTH_CACHE)
def _decoded_depth(path: str, unit_m: float, mtime_ns: int, size: int) -> np.ndarray:
    d = load_depth(path, unit_m)
    d.setflags(write=False)
    return d


def cross_area_cities(root) -> dict:
    """``{"train": [...], "test": [...]}`` city names of the cross-area setting under ``root``.

    Real VIGOR: SPEC's fixed split (NewYork+Seattle / SanFrancisco+Chicago), for the cities present;
    synthetic cities: the ``cross_area_role`` in each ``meta.json``.
    """
    root = Path(root)
    out = {"train": [], "test": []}
    for d in sorted(p for p in root.iterdir() if p.is_dir() and p.name != "splits"):
        meta = read_meta(root, d.name)
        if meta is not None and meta.get("cross_area_role") in out:
            out[meta["cross_area_role"]].append(d.name)
        else:
            for role, cities in CROSS_AREA.items():
                if d.name in cities:
                    out[role].append(d.name)
    return out


def list_tiles(root, city):
    """Every reference tile of a city's ``satellite_list.txt``: ``(ids, paths, centre lat, centre
    lon)`` (deg, from the names)."""
    root = Path(root)
    names = read_satellite_list(root, city)
    lst = root / "splits" / city / "satellite_list.txt"
    if not names:
        raise SlicecliError("satellite list is empty", path=lst)
    lat, lon, seen = np.empty(len(names)), np.empty(len(names)), {}
    for i, n in enumerate(names):
        if n in seen:
            raise SlicecliError(f"tile {n} listed twice (entries {seen[n] + 1} and {i + 1})", path=lst)
        seen[n] = i
        lat[i], lon[i] = parse_tile_name(n, path=lst, line=i + 1)
    return names, [root / city / "satellite" / n for n in names], lat, lon


def depth_scene_points(depth, pano_shape, rotation: float, slicing, camera_xy, mpp: float, heading: float,
                       tile_size: int, depth_path=None):
    """Per-slice scene points (n, 2) (tile px) from a depth map (H, W) (m) of the north-aligned
    panorama of shape ``pano_shape``: the depth is rolled by ``rotation`` (deg) as the panorama
    was, then :func:`slicecli.slicing.scene_positions` at the camera pixel ``camera_xy`` (px),
    ``mpp`` (m/px) and the rolled panorama's ``heading`` (deg)."""
    from slicecli.slicing import roll_panorama, scene_positions

    if depth.shape[:2] != pano_shape[:2]:
        raise SlicecliError(f"depth map is {depth.shape[1]} x {depth.shape[0]}, panorama is "
                            f"{pano_shape[1]} x {pano_shape[0]}", path=depth_path)
    depth = rolled_depths.get((digest(depth), float(rotation)), lambda: freeze(roll_panorama(depth, rotation)[0]))
    scene, _ = scene_positions(depth, slicing, camera_xy, mpp, heading, tile_size)
    return scene


#: the last rolled depth maps, by content and rotation, frozen: a query's candidate tiles share
#: one roll (2 MB copied per pair before) and :func:`slicecli.slicing.scene_offsets` hashes it once
rolled_depths = LRU(DEPTH_CACHE)


class VigorLayout(TileFolderLayout):
    """The VIGOR layout's geometry: tiles named by their centre lat/lon, north-up, one m/px per
    city (:class:`CityInfo`), a tile's local frame around its centre (SPEC tile frame: x east,
    y south, centre ``S/2``)."""

    name = "vigor"
    positive_half = CENTRAL_QUARTER_HALF  # SPEC 5.1: the positive's central quarter holds the camera

    def read_split(self, root, city, split="same_area_test", **kw) -> Split:
        return read_split(root, city, split, **kw)

    def list_tiles(self, root, city):
        return list_tiles(root, city)

    def camera_pixel(self, info: CityInfo, query: Query, ref_id: str, tile_path) -> tuple:
        """Camera pixel ``(x, y)`` (px) of ``query`` in tile ``ref_id``: the split file's offsets
        for one of its four tiles, else from the lat/lon in the names."""
        tref = next((t for t in query.tiles if t.name == ref_id), None)
        if tref is not None:
            return tref.x, tref.y
        lat, lon = parse_tile_name(ref_id)
        return camera_pixel_from_latlon(query, TileRef(ref_id, Path(tile_path), lat, lon, 0, 0, 0, 0), info)

    def pixel_latlon(self, info: CityInfo, ref_id: str, x: float, y: float, *, mpp: float, tile_shift=(0.0, 0.0)):
        """``(lat, lon)`` (deg) of pixel ``(x, y)`` of tile ``ref_id`` at ``mpp`` (m/px): the local
        projection around the tile centre named in ``ref_id`` (``tile_shift``: not used)."""
        from slicecli.geo import local_to_latlon

        S = info.tile_size
        lat0, lon0 = parse_tile_name(ref_id)
        return local_to_latlon((x - S / 2) * mpp, (S / 2 - y) * mpp, lat0, lon0)

    def tile_centres(self, ref_ids, *, root=None, city=None, tile_size=None):
        """``(lat, lon)``, each ``(N,)`` deg, of the tile centres named in ``ref_ids``."""
        out = np.array([parse_tile_name(n) for n in ref_ids], float).reshape(-1, 2)
        return out[:, 0], out[:, 1]

    def scene_points(self, info: CityInfo, *, depth_path, pano, rotation: float, slicing, heading: float,
                     camera_xy, mpp: float, **_):
        """Per-slice scene-point truth ``(n, 2)`` (tile px) of one pair: the panorama's depth map
        (``pano``: the north-aligned panorama, (H, W, 3), that was rolled by ``rotation`` deg to
        ``heading`` deg), back-projected from the camera pixel ``camera_xy`` (px) at ``mpp`` (m/px).
        The keywords only another layout needs are accepted and not used."""
        depth = cached_depth(depth_path, info.depth_unit_m)
        return depth_scene_points(depth, pano.shape, rotation, slicing, camera_xy, mpp, heading, info.tile_size,
                                  depth_path)


LAYOUT = VigorLayout()
