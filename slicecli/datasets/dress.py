"""Reader for the DReSS-D layout (the Slice-Loc paper's dataset, as the public code reads it).

::

    <root>/<City>/panorama/<City>,<flag>,<lat>,<lon>,<hei>,<year>.jpg       north-centred
    <root>/<City>/depth/North/<same name without .jpg>.depthmap.jpg          8-bit, 1/4 size each
                                                                             axis, 0.2 m per unit,
                                                                             255 = no depth
    <root>/<City>/sat_img/<flag>/satellite.jpg + tl_pos.txt                  the panorama's own
                                                                             tile; tl_pos: "lon lat"
                                                                             of its top-left, then
                                                                             bottom-right corner
    <root>/split_slice_loc/<City>/{pano_label_balanced.txt (cross-area),
                                   same_area_balanced_train.txt, same_area_balanced_test.txt}
                                   lines "<panorama file name> o_rand x_rand y_rand"

Each query's reference is its own ``sat_img/<flag>`` tile (id ``<flag>/satellite.jpg``); the
evaluation translates it by ``160 (x_rand, y_rand)`` px of the raw tile, so the camera lies at
the raw tile's centre + that shift, and applies the orientation noise ``o_rand *
rotation_noise`` (the public dataset's protocol; ``slicecli localize`` follows it on this
layout). The query id is the panorama's ``flag`` (the public ``Pose3DoF/<flag>.npy`` name).

Geography as the public code: the UTM zone of the tile's top-left corner (pyproj; EPSG 326zz
north, 327zz south), degrees per pixel from ``tl_pos.txt``, metres per degree from the UTM
distance of a 1e-5 deg step at the corner; a raw tile's metres per pixel = the mean of
``lon_ratio |dlon/px|`` and ``lat_ratio |dlat/px|``. The public code takes one tile's value for a
whole city; slicecli computes it per tile (``Query.meters_per_pixel``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from slicecli.datasets.types import TileFolderLayout
from slicecli.errors import SlicecliError

SPLIT_DIR = "split_slice_loc"
SPLIT_FILES = {
    "same_area_train": "same_area_balanced_train.txt",
    "same_area_test": "same_area_balanced_test.txt",
    "cross_area": "pano_label_balanced.txt",
}
SHIFT_PX = 160.0  # the public evaluation's translation range, raw-tile px
DEPTH_UNIT_M = 0.2
DEPTH_INVALID = 255
DEPTH_SCALE = 4  # the depth map is 1/4 of the panorama in each axis


def is_dress(root) -> bool:
    """True if ``root`` is laid out as DReSS-D (its split folder, or a city with ``sat_img``)."""
    root = Path(root)
    if (root / SPLIT_DIR).is_dir():
        return True
    return root.is_dir() and any((d / "sat_img").is_dir() for d in root.iterdir() if d.is_dir())


def parse_pano_name(name: str, *, path=None, line=None) -> dict:
    """``<City>,<flag>,<lat>,<lon>,<hei>,<year>.jpg`` -> dict (the public decom_pano_name)."""
    stem = name[:-4] if name.lower().endswith(".jpg") else name
    parts = stem.split(",")
    if len(parts) != 6 or not all(parts[:2]):
        raise SlicecliError(f"panorama name {name!r} is not six comma-separated fields "
                            "(City,flag,lat,lon,hei,year)", path=path, line=line)
    try:
        lat, lon, hei = float(parts[2]), float(parts[3]), float(parts[4])
    except ValueError:
        raise SlicecliError(f"panorama name {name!r}: lat, lon, hei must be numbers", path=path, line=line) from None
    if not (math.isfinite(lat) and math.isfinite(lon) and -90 <= lat <= 90 and -180 <= lon <= 180):
        raise SlicecliError(f"panorama name {name!r}: lat/lon out of range", path=path, line=line)
    return {"stem": stem, "city": parts[0], "flag": parts[1], "lat": lat, "lon": lon, "hei": hei, "year": parts[5]}


def read_tl_pos(path) -> tuple:
    """``(tl_lon, tl_lat, br_lon, br_lat)`` from a ``tl_pos.txt``."""
    path = Path(path)
    if not path.is_file():
        raise SlicecliError("tl_pos.txt not found (the tile's corner coordinates)", path=path)
    try:
        rows = [r.split() for r in path.read_text(encoding="utf-8-sig").splitlines() if r.strip()]
    except UnicodeDecodeError:
        raise SlicecliError("tl_pos.txt is not UTF-8 text", path=path) from None
    if len(rows) < 2 or any(len(r) < 2 for r in rows[:2]):
        raise SlicecliError("tl_pos.txt needs two lines 'lon lat' (top-left, bottom-right)", path=path)
    try:
        v = [float(rows[0][0]), float(rows[0][1]), float(rows[1][0]), float(rows[1][1])]
    except ValueError:
        raise SlicecliError("tl_pos.txt: 'lon lat' must be numbers", path=path) from None
    if not all(math.isfinite(x) for x in v) or v[0] == v[2] or v[1] == v[3]:
        raise SlicecliError("tl_pos.txt: corners must be finite and distinct", path=path)
    if not (-180 <= v[0] <= 180 and -90 <= v[1] <= 90 and -180 <= v[2] <= 180 and -90 <= v[3] <= 90):
        raise SlicecliError("tl_pos.txt: lon/lat out of range", path=path)
    return tuple(v)


def utm_epsg(lon: float, lat: float) -> int:
    """The public zone rule: zone ``int((lon + 180) / 6) + 1``, EPSG 326zz north, 327zz south."""
    zone = min(int((lon + 180.0) / 6.0) + 1, 60)
    return (32600 if lat >= 0 else 32700) + zone


@lru_cache(maxsize=64)
def _transformer(epsg: int):
    try:
        from pyproj import Transformer
    except ImportError as exc:
        raise SlicecliError(f"the DReSS-D layout needs pyproj (pip install pyproj): {exc}") from None
    return Transformer.from_crs(4326, epsg, always_xy=True)


@dataclass(frozen=True)
class TileGeo:
    """A raw tile's geography: corners, degrees per pixel, UTM metres per degree at its corner."""

    tl_lon: float
    tl_lat: float
    sol_lon: float  # deg per px (east)
    sol_lat: float  # deg per px (south: usually negative)
    size: int
    epsg: int
    lon_ratio: float  # m per deg of longitude
    lat_ratio: float  # m per deg of latitude

    @classmethod
    def from_file(cls, tl_path, size: int) -> "TileGeo":
        tl_lon, tl_lat, br_lon, br_lat = read_tl_pos(tl_path)
        epsg = utm_epsg(tl_lon, tl_lat)
        t = _transformer(epsg)
        x1, y1 = t.transform(tl_lon, tl_lat)
        x2, y2 = t.transform(tl_lon + 1e-5, tl_lat)
        x3, y3 = t.transform(tl_lon, tl_lat + 1e-5)
        return cls(tl_lon, tl_lat, (br_lon - tl_lon) / size, (br_lat - tl_lat) / size, int(size), epsg,
                   math.hypot(x2 - x1, y2 - y1) / 1e-5, math.hypot(x3 - x1, y3 - y1) / 1e-5)

    @property
    def meters_per_pixel(self) -> float:
        return (self.lon_ratio * abs(self.sol_lon) + self.lat_ratio * abs(self.sol_lat)) / 2.0

    def to_pixel(self, lon, lat):
        """Pixel (x, y) of lon/lat (pixel centres at integers, as the public Geo2Ispace)."""
        return (np.asarray(lon) - self.tl_lon) / self.sol_lon - 0.5, (np.asarray(lat) - self.tl_lat) / self.sol_lat - 0.5

    def to_lonlat(self, x, y):
        return (np.asarray(x) + 0.5) * self.sol_lon + self.tl_lon, (np.asarray(y) + 0.5) * self.sol_lat + self.tl_lat


@lru_cache(maxsize=4096)
def _tile_geo(path: str, size: int, mtime_ns: int) -> TileGeo:
    return TileGeo.from_file(path, size)


def tile_geo(tl_path, size: int) -> TileGeo:
    """:meth:`TileGeo.from_file`, cached per file (and its modification time): outputs and truth
    ask for the same tile's geography once per pair and row."""
    p = Path(tl_path)
    try:
        mtime = p.stat().st_mtime_ns
    except OSError:
        return TileGeo.from_file(p, size)  # the one-line "not found" error
    return _tile_geo(str(p), int(size), mtime)


def split_path(root, city, split) -> Path:
    root = Path(root)
    if split in SPLIT_FILES:
        return root / SPLIT_DIR / city / SPLIT_FILES[split]
    p = Path(split)
    if p.exists() or p.is_absolute() or len(p.parts) > 1:
        return p
    return root / SPLIT_DIR / city / p


def _image_size(path: Path):
    from slicecli.images import header

    w, h, _ = header(path)
    return w, h


def read_split(root, city, split="same_area_test", *, skip_bad: bool = False, check_files: bool = True,
               check_images: bool = True):
    """A DReSS-D split -> :class:`slicecli.datasets.types.Split` (the same queries every stage
    reads): per query its own tile (shifted camera truth), depth map, o_rand and metres per pixel.

    Bad lines (not four fields, a panorama name that is not six comma-separated fields, a missing
    panorama, tile or ``tl_pos.txt``, a tile of another size than the city's, a wrongly sized
    depth map) raise one-line errors naming the file and line; ``skip_bad`` skips and counts them.
    """
    from slicecli.datasets.types import CityInfo, Query, Split, TileRef, read_lines
    from slicecli.datasets.vigor import read_meta
    from slicecli.images import image_problem

    root = Path(root)
    city_dir = root / city
    if not city_dir.is_dir():
        raise SlicecliError(f"city {city!r}: no such folder", path=city_dir)
    path = split_path(root, city, split)
    lines = read_lines(path)
    meta = read_meta(root, city)
    queries, skipped, sizes, mpps = [], [], {}, []
    counts = {"missing_panoramas": 0, "missing_tiles": 0, "bad_images": 0, "malformed_lines": 0}
    for ln, text in enumerate(lines, 1):
        tok = text.split()
        if not tok:
            continue
        try:
            if len(tok) != 4:
                counts["malformed_lines"] += 1
                raise SlicecliError(f"expected 4 fields (name o_rand x_rand y_rand), got {len(tok)}", path=path, line=ln)
            info = parse_pano_name(tok[0], path=path, line=ln)
            try:
                o_rand, x_rand, y_rand = (float(t) for t in tok[1:])
            except ValueError:
                counts["malformed_lines"] += 1
                raise SlicecliError("o_rand, x_rand, y_rand must be numbers", path=path, line=ln) from None
            if not all(math.isfinite(v) and abs(v) <= 1.0 for v in (o_rand, x_rand, y_rand)):
                counts["malformed_lines"] += 1
                raise SlicecliError("o_rand, x_rand, y_rand must lie in [-1, 1]", path=path, line=ln)
            pano_path = city_dir / "panorama" / tok[0]
            tdir = city_dir / "sat_img" / info["flag"]
            tile = tdir / "satellite.jpg"
            if check_files:
                bad = image_problem(pano_path) if check_images else (None if pano_path.exists() else "missing")
                if bad:
                    counts["missing_panoramas" if bad == "missing" else "bad_images"] += 1
                    raise SlicecliError(f"panorama {tok[0]} {'not found' if bad == 'missing' else bad}",
                                        path=path, line=ln)
                bad = image_problem(tile) if check_images else (None if tile.exists() else "missing")
                if bad:
                    counts["missing_tiles" if bad == "missing" else "bad_images"] += 1
                    raise SlicecliError(f"tile {info['flag']}/satellite.jpg {'not found' if bad == 'missing' else bad}",
                                        path=path, line=ln)
            if not tile.exists():
                raise SlicecliError(f"tile {info['flag']}/satellite.jpg not found", path=path, line=ln)
            w, h = sizes.get(tile) or _image_size(tile)
            sizes[tile] = (w, h)
            if w != h:
                raise SlicecliError(f"tile is {w} x {h} px, not square", path=tile)
            if sizes and len({s[0] for s in sizes.values()}) > 1:
                first = next(iter(sizes.values()))[0]
                raise SlicecliError(f"tile is {w} px wide, the city's others {first} px", path=tile)
            geo = tile_geo(tdir / "tl_pos.txt", w)
            depth = city_dir / "depth" / "North" / f"{info['stem']}.depthmap.jpg"
            if check_files and not depth.exists():
                counts["bad_images"] += 1
                raise SlicecliError(f"depth map of {tok[0]} not found ({depth})", path=path, line=ln)
            if check_files and check_images:
                from slicecli.images import header

                dw, dh, _ = header(depth)
                pw, ph, _ = header(pano_path)
                if (dw * DEPTH_SCALE, dh * DEPTH_SCALE) != (pw, ph):
                    counts["bad_images"] += 1
                    raise SlicecliError(f"depth map is {dw} x {dh} px, the panorama {pw} x {ph} "
                                        f"(expected 1/{DEPTH_SCALE} in each axis)", path=depth)
            sx, sy = SHIFT_PX * x_rand, SHIFT_PX * y_rand
            x, y = w / 2.0 + sx, h / 2.0 + sy
            lon_c, lat_c = geo.to_lonlat(w / 2.0, h / 2.0)
            ref = TileRef(f"{info['flag']}/satellite.jpg", tile, float(lat_c), float(lon_c), float(y - h / 2.0),
                          float(w / 2.0 - x), x, y)
            lat, lon = info["lat"], info["lon"]
            queries.append(Query(info["flag"], tok[0], pano_path, lat, lon, ref, (),
                                 depth if depth.exists() else None, 0.0, ln, (sx, sy), o_rand, geo.meters_per_pixel))
            mpps.append(geo.meters_per_pixel)
        except SlicecliError as exc:
            if not skip_bad:
                raise
            skipped.append((ln, exc.message))
    if not queries:
        raise SlicecliError("no usable line in split file" + (f" ({len(skipped)} skipped)" if skipped else ""), path=path)
    S = next(iter(sizes.values()))[0]
    cinfo = CityInfo(root, city, S, float(np.median(mpps)), "tl_pos.txt (UTM, per tile; the median shown)",
                     meta is not None, meta, 1.0, DEPTH_UNIT_M, "dress-d")
    return Split(cinfo, path, queries, skipped, **counts)


def load_depth(path, shape=None) -> np.ndarray:
    """(H, W) float32 range along each ray (m), 0 = no depth, from a DReSS-D ``.depthmap.jpg``:
    8-bit, 0.2 m per unit, 255 = invalid, 1/4 of the panorama in each axis. With ``shape`` (the
    panorama's (H, W)) it is upsampled by nearest neighbour, as the public reader indexes it at
    ``pixel / 4``."""
    import cv2

    from slicecli.images import read_image

    d = read_image(path, "depth map")[..., 0].astype(np.float32)  # the public code reads channel 0
    if shape is not None:
        H, W = shape[:2]
        if (d.shape[1] * DEPTH_SCALE, d.shape[0] * DEPTH_SCALE) != (W, H):
            raise SlicecliError(f"depth map is {d.shape[1]} x {d.shape[0]} px, the panorama {W} x {H} "
                                f"(expected 1/{DEPTH_SCALE} in each axis)", path=path)
        d = cv2.resize(d, (W, H), interpolation=cv2.INTER_NEAREST)
    return np.where(d >= DEPTH_INVALID, 0.0, d * DEPTH_UNIT_M).astype(np.float32)


def list_tiles(root, city):
    """Every ``sat_img/<flag>`` tile of a city: ``(ids, paths, centre lat, centre lon)``."""
    root = Path(root)
    base = root / city / "sat_img"
    if not base.is_dir():
        raise SlicecliError("no sat_img folder", path=base)
    ids, paths, lat, lon = [], [], [], []
    for d in sorted(p for p in base.iterdir() if p.is_dir()):
        tile = d / "satellite.jpg"
        if not tile.exists():
            raise SlicecliError("satellite.jpg not found", path=tile)
        w, _ = _image_size(tile)
        geo = tile_geo(d / "tl_pos.txt", w)
        lo, la = geo.to_lonlat(w / 2.0, w / 2.0)
        ids.append(f"{d.name}/satellite.jpg")
        paths.append(tile)
        lat.append(float(la))
        lon.append(float(lo))
    if not ids:
        raise SlicecliError("no tiles in sat_img", path=base)
    return ids, paths, np.array(lat), np.array(lon)


#: ground distance (m) beyond which find_coor's 20-m UTM box cannot hold a point (its corners
#: are 28.3 m away; 6 % margin over the ~1e-5 difference of the two distances)
PRUNE_M = 30.0


def find_coor_scene(depth_path, pano_shape, geo: TileGeo, lon0: float, lat0: float, rand: float, n: int = 12,
                    fov: float = 90.0, pitch: float = 30.0, size: int = 512) -> np.ndarray:
    """Per-slice scene points (raw-tile px, the public slice order) as the public preprocessing's
    ``find_coor`` computes them: slice ``i`` cut at ``theta = 360 i / n + rand`` (its
    crop_panorama_image maps, :func:`slicecli.slicing.sliceloc_maps`), the 8-bit depth read at
    ``pixel / 4`` (255 = none, 0.2 m per unit), each point ``Z`` along its ray from the camera's
    lon/lat (``lon0 + Z sin(phi) sin(theta) / lon_ratio``, ``lat0 + Z sin(phi) cos(theta) /
    lat_ratio``), kept within a 20-m box in UTM around the camera, projected into the tile through
    ``tl_pos.txt`` and averaged; without any, the point 80 px ahead of the tile centre.
    Returns ``(n, 2)``."""
    from slicecli.images import read_image
    from slicecli.slicing import sliceloc_maps

    d = read_image(depth_path, "depth map")[..., 0].astype(np.float64)
    H, W = pano_shape[:2]
    if (d.shape[1] * DEPTH_SCALE, d.shape[0] * DEPTH_SCALE) != (W, H):
        raise SlicecliError(f"depth map is {d.shape[1]} x {d.shape[0]} px, the panorama {W} x {H} "
                            f"(expected 1/{DEPTH_SCALE} in each axis)", path=depth_path)
    t = _transformer(geo.epsg)
    x0, y0 = t.transform(lon0, lat0)
    box = UtmBox(t, lon0, lat0, x0, y0, 20.0)
    c = geo.size / 2.0
    out = np.empty((n, 2))
    for i in range(n):
        theta = 360.0 * i / n + rand
        col, row = sliceloc_maps(W, H, size, fov, pitch, theta)
        ui, vi = col.ravel().astype(np.float64) / 4.0, row.ravel().astype(np.float64) / 4.0
        u = ui / d.shape[1] * 2.0 * np.pi - np.pi
        v = vi / d.shape[0] * np.pi
        iu = np.minimum(ui.astype(int), d.shape[1] - 1)
        iv = np.minimum(vi.astype(int), d.shape[0] - 1)
        z = d[iv, iu]
        # a point's UTM offset from the camera is its ground offset z sin(phi) (m) to ~1e-5
        # (UtmBox): farther than PRUNE_M it is outside the box (corners at 20 sqrt(2) = 28.3 m),
        # so it is dropped before the trigonometry; the kept points are the same
        ok = (z < DEPTH_INVALID) & (z * DEPTH_UNIT_M * np.sin(v) <= PRUNE_M)
        pt = None
        if ok.any():
            th, ph, z = u[ok], v[ok], z[ok] * DEPTH_UNIT_M
            lon = lon0 + z * np.sin(ph) * np.sin(th) / geo.lon_ratio
            lat = lat0 + z * np.sin(ph) * np.cos(th) / geo.lat_ratio
            keep = box.inside(lon, lat)
            if keep.any():
                px, py = geo.to_pixel(lon[keep], lat[keep])
                pt = (float(np.mean(px)), float(np.mean(py)))
        if pt is None:  # the public default: 80 px from the centre, along the slice
            a = math.radians(-rand - theta)
            dx, dy = 0.0, 80.0
            pt = (math.cos(a) * dx + math.sin(a) * dy + c, -math.sin(a) * dx + math.cos(a) * dy + c)
        out[i] = pt
    return out


class UtmBox:
    """``find_coor``'s test ``|x - x0| < half and |y - y0| < half`` of points in UTM metres around
    the camera (``x0, y0`` = its UTM position), decided without projecting most points: the UTM
    offset of a point within ~30 m of the camera is its lon/lat offset times the projection's
    Jacobian at the camera to within ~0.2 mm (the second-order terms: r^2 / R_earth, plus the
    finite difference's error over ``STEP_DEG``), so a point whose linearised offset is farther
    than ``MARGIN_M`` (5 cm) from the box's edges is inside or outside as its projection says;
    only the points within the margin are projected. The same points are kept as by projecting
    all of them (the public code), and the check on each call's farthest points falls back to
    projecting everything if the linearisation were ever off by a tenth of the margin."""

    STEP_DEG = 1e-4  # ~10 m: the finite-difference step of the Jacobian
    MARGIN_M = 0.05

    def __init__(self, t, lon0, lat0, x0, y0, half):
        self.t, self.lon0, self.lat0, self.x0, self.y0, self.half = t, lon0, lat0, x0, y0, half
        h = self.STEP_DEG
        xe, ye = t.transform(lon0 + h, lat0)
        xn, yn = t.transform(lon0, lat0 + h)
        self.J = np.array([[xe - x0, xn - x0], [ye - y0, yn - y0]]) / h

    def exact(self, lon, lat):
        """``(inside (N,) bool, x, y)``: every point projected (the public code's test)."""
        xs, ys = self.t.transform(lon, lat)
        return (np.abs(xs - self.x0) < self.half) & (np.abs(ys - self.y0) < self.half), xs, ys

    def inside(self, lon, lat):
        """(N,) bool: the points (lon, lat deg) inside the box."""
        dlon, dlat = lon - self.lon0, lat - self.lat0
        lx = self.J[0, 0] * dlon + self.J[0, 1] * dlat
        ly = self.J[1, 0] * dlon + self.J[1, 1] * dlat
        m = np.maximum(np.abs(lx), np.abs(ly))
        edge = np.abs(m - self.half) <= self.MARGIN_M
        keep = m < self.half
        # the linearisation checked where it is worst among these points: the farthest ones
        r2 = lx * lx + ly * ly
        far = np.argpartition(-r2, 7)[:8] if r2.size > 8 else np.arange(r2.size)
        _, xs, ys = self.exact(lon[far], lat[far])
        if np.max(np.hypot(xs - self.x0 - lx[far], ys - self.y0 - ly[far]), initial=0.0) > self.MARGIN_M / 10:
            return self.exact(lon, lat)[0]
        if edge.any():
            keep[edge] = self.exact(lon[edge], lat[edge])[0]
        return keep


class DressLayout(TileFolderLayout):
    """The DReSS-D layout's geometry: every tile has its own ``tl_pos.txt`` corners (and so its
    own m/px), a reference id ``<flag>/satellite.jpg`` names its folder, and a query's truth lies
    in its own tile translated by the query's ``tile_shift`` (raw px)."""

    name = "dress-d"
    positive_half = None  # every query has its own tile: no grid of overlapping tiles, no semi-positive

    def read_split(self, root, city, split="same_area_test", **kw):
        return read_split(root, city, split, **kw)

    def list_tiles(self, root, city):
        return list_tiles(root, city)

    @staticmethod
    def geo(info, ref_id: str) -> TileGeo:
        """The geography of tile ``ref_id`` of the city of ``info`` (its ``tl_pos.txt``)."""
        return tile_geo(info.tile_dir / Path(ref_id).parent / "tl_pos.txt", info.tile_size)

    def camera_pixel(self, info, query, ref_id: str, tile_path) -> tuple:
        """Camera pixel ``(x, y)`` (px) of ``query`` in tile ``ref_id`` (its own: the split's
        truth; another query's: the camera's lat/lon through that tile's corners, shifted as
        the query's tile is)."""
        if ref_id == query.positive.name:
            return query.positive.x, query.positive.y
        geo = tile_geo(Path(tile_path).parent / "tl_pos.txt", info.tile_size)
        px, py = geo.to_pixel(query.lon, query.lat)
        return float(px) + query.tile_shift[0], float(py) + query.tile_shift[1]

    def pixel_latlon(self, info, ref_id: str, x: float, y: float, *, mpp=None, tile_shift=(0.0, 0.0)):
        """``(lat, lon)`` (deg) of pixel ``(x, y)`` of tile ``ref_id`` in the frame shifted by
        ``tile_shift`` (px): the tile's own corners (``mpp``: not used)."""
        sx, sy = tile_shift
        lon, lat = self.geo(info, ref_id).to_lonlat(x - sx, y - sy)
        return float(lat), float(lon)

    def tile_centres(self, ref_ids, *, root, city, tile_size):
        """``(lat, lon)``, each ``(N,)`` deg, of the centres of tiles ``ref_ids`` of ``city`` under
        ``root`` (tiles of ``tile_size`` px), through each tile's ``tl_pos.txt``."""
        base = Path(root) / city / "sat_img"
        S = int(tile_size)
        out = []
        for n in ref_ids:
            lon, lat = tile_geo(base / Path(n).parent / "tl_pos.txt", S).to_lonlat(S / 2.0, S / 2.0)
            out.append((float(lat), float(lon)))
        out = np.array(out, float).reshape(-1, 2)
        return out[:, 0], out[:, 1]

    def scene_points(self, info, *, depth_path, pano, rotation: float, slicing, heading: float, camera_xy,
                     mpp: float, tile_path, camera_lonlat, tile_shift, own_tile: bool):
        """Per-slice scene-point truth ``(n, 2)`` (tile px) of one pair. On the query's own tile:
        the public ``find_coor`` on the original panorama (it reads the depth map itself; camera
        at ``camera_lonlat`` = (lon, lat) deg), then the evaluation's ``tile_shift`` (px), in this
        project's slice order; on another tile: the depth map back-projected as on VIGOR."""
        if own_tile:
            geo = tile_geo(Path(tile_path).parent / "tl_pos.txt", info.tile_size)
            n = slicing.n
            pub = find_coor_scene(depth_path, pano.shape, geo, camera_lonlat[0], camera_lonlat[1], rotation, n,
                                  slicing.hfov, slicing.pitch, slicing.size) + np.asarray(tile_shift)
            return pub[(np.arange(n) + n // 2) % n]
        from slicecli.datasets.vigor import depth_scene_points

        depth = load_depth(depth_path, pano.shape)
        return depth_scene_points(depth, pano.shape, rotation, slicing, camera_xy, mpp, heading, info.tile_size,
                                  depth_path)


LAYOUT = DressLayout()
