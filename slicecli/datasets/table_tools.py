"""The table layout's tools (``slicecli dataset``): :func:`check` a table folder, one line per
problem, and :func:`convert` a VIGOR or DReSS-D tree into tables (see
:mod:`slicecli.datasets.table` for the tables' columns).

convert keeps what localization reads: the query ids, the panoramas, depth maps and tiles (paths
relative to the new table folder), the camera lat/lon, the heading, the positive tile and the
camera pixel in it as the split file gives it (VIGOR's offsets, so a run on the tables gives the
same rows), the splits (``test``, ``train``; a row only in the cross-area file has no split
name), the tiles' centres and m/px (DReSS-D: the corners of ``tl_pos.txt`` and its UTM m/px),
and the camera height and depth unit (``dataset.json``). DReSS-D's evaluation protocol (the
tile translated by the split's ``x_rand, y_rand``, the orientation draw ``o_rand``) belongs to
that layout and is not carried: the tables hold the raw tiles (camera at the pixel the
geography gives).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path

from slicecli.datasets.table import (QUERIES, QUERY_COLUMNS, TILE_COLUMNS, TILES, Locator, Row, Tiles, parse_query,
                                     parse_tile, read_settings, read_table, tile_size_of)
from slicecli.datasets.types import SplitFileMissing
from slicecli.errors import SlicecliError

#: The split files convert reads, in order (a query's first appearance gives its row), and the
#: split name its rows get.
CONVERT_SPLITS = (("same_area_test", "test"), ("same_area_train", "train"), ("cross_area", ""))
SCALE_TOLERANCE = 0.01  # corner tiles whose east and north scales differ more are not square in metres


# --------------------------------------------------------------------------------------------
# check


def table_folders(path) -> list:
    """``path`` if it is a table folder, else its sub-folders that are (sorted)."""
    path = Path(path)
    if (path / QUERIES).is_file() or (path / TILES).is_file():
        return [path]
    if not path.is_dir():
        raise SlicecliError("no such folder", path=path)
    found = sorted(d for d in path.iterdir() if d.is_dir() and ((d / QUERIES).is_file() or (d / TILES).is_file()))
    if not found:
        raise SlicecliError(f"not a table folder (no {QUERIES} / {TILES}, nor a sub-folder with them)", path=path)
    return found


def _image_size(path: Path, kind: str, decode: bool, depth: bool = False):
    """``(w, h)`` of an image that exists and decodes (``decode``: every pixel, else the header;
    ``depth``: a 16-bit single-channel PNG)."""
    from slicecli.images import header, image_problem, read_image

    if not path.exists():
        raise SlicecliError(f"{kind} not found", path=path)
    if decode:
        img = read_image(path, kind, depth=depth)
        return img.shape[1], img.shape[0]
    why = image_problem(path)
    if why:
        raise SlicecliError(f"{kind}: {why}", path=path)
    return header(path)[:2]


def _depth_size(path: Path, decode: bool):
    from slicecli.formats import load_npy

    if path.suffix.lower() == ".npy":
        if not path.exists():
            raise SlicecliError("depth map not found", path=path)
        d = load_npy(path, "depth map")
        if d.ndim != 2:
            raise SlicecliError(f"depth map must be 2-D, got shape {d.shape}", path=path)
        return d.shape[1], d.shape[0]
    return _image_size(path, "depth map", decode, depth=not str(path).endswith(".depthmap.jpg"))


def check(table_dir, *, decode: bool = True, progress=None) -> list:
    """Every problem of the table folder ``table_dir`` as one line each (empty: none): bad
    cells, duplicate ids, coordinates out of range, missing or undecodable images (``decode``:
    every pixel, else headers only), tiles that are not square or not the first tile's size,
    panoramas that are not 2:1, depth maps of another size, queries no tile contains, corner
    tiles not square in metres. ``progress(n)`` is called once per row checked."""
    table_dir = Path(table_dir)
    problems = []

    def note(exc):
        problems.append(str(exc))

    tiles = _check_tiles(table_dir, decode, note, progress)
    if tiles is None:
        return problems
    try:
        read_settings(table_dir)
    except SlicecliError as exc:
        note(exc)
    try:
        header, rows, lines = read_table(table_dir / QUERIES, "queries CSV", ("id", "pano"), QUERY_COLUMNS)
    except SlicecliError as exc:
        note(exc)
        return problems
    locator, seen = Locator(tiles), {}
    for rec, ln in zip(rows, lines):
        if progress:
            progress(1)
        try:
            row = Row(table_dir / QUERIES, ln, header, rec)
            q, pos, _ = parse_query(row, table_dir, tiles, locator)
        except SlicecliError as exc:
            note(exc)
            continue
        if q["id"] in seen:
            note(row.error("id", f"query {q['id']!r} listed twice (lines {seen[q['id']]} and {ln})"))
        seen.setdefault(q["id"], ln)
        try:
            w, h = _image_size(q["pano_path"], "panorama", decode)
            if w != 2 * h:
                raise SlicecliError(f"panorama is {w} x {h} px, not 2:1 equirectangular", path=q["pano_path"])
        except SlicecliError as exc:
            note(row.error("pano", str(exc)))
            continue
        if q["depth"] is not None:
            try:
                dw, dh = _depth_size(q["depth"], decode)
                k = 4 if str(q["depth"]).endswith(".depthmap.jpg") else 1
                if (dw * k, dh * k) != (w, h):
                    raise SlicecliError(f"depth map is {dw} x {dh} px, the panorama {w} x {h}"
                                        + (" (expected 1/4 in each axis)" if k == 4 else ""), path=q["depth"])
            except SlicecliError as exc:
                note(row.error("depth", str(exc)))
    return problems


def _check_tiles(table_dir: Path, decode: bool, note, progress) -> Tiles | None:
    """tiles.csv's rows checked one by one (problems to ``note``); the readable tiles, or None
    when the table cannot be read at all."""
    from slicecli.geo import latlon_to_local

    path = table_dir / TILES
    try:
        header, rows, lines = read_table(path, "tiles CSV", ("id", "image"), TILE_COLUMNS)
    except SlicecliError as exc:
        note(exc)
        return None
    S, out, by_id = None, [], {}
    for rec, ln in zip(rows, lines):
        if progress:
            progress(1)
        try:
            row = Row(path, ln, header, rec)
            img = row.path_of("image", table_dir, True)
            try:
                w, h = _image_size(img, "tile", decode)
            except SlicecliError as exc:
                raise row.error("image", str(exc)) from None
            if w != h:
                raise row.error("image", f"{img}: tile is {w} x {h} px, not square")
            S = S or w
            if w != S:
                raise row.error("image", f"{img}: tile is {w} px wide, the first tile {S} px")
            t = parse_tile(row, table_dir, lambda w=w: w)
        except SlicecliError as exc:
            note(exc)
            continue
        if t.id in by_id:
            note(row.error("id", f"tile {t.id!r} listed twice (lines {by_id[t.id].line} and {ln})"))
            continue
        corners = [row.number(c) for c in ("tl_lat", "tl_lon", "br_lat", "br_lon")] if "tl_lat" in header else None
        if corners and all(v is not None for v in corners):
            east, north = latlon_to_local([corners[2], corners[0]], [corners[3], corners[1]], t.lat, t.lon)
            ex, ny = float(east[0] - east[1]), float(north[1] - north[0])
            if abs(ex - ny) > SCALE_TOLERANCE * max(ex, ny):
                note(row.error("tl_lat", f"tile spans {ex:.2f} m east but {ny:.2f} m north: not square"))
        by_id[t.id] = t
        out.append(t)
    if not out:
        note(SlicecliError("no usable tile", path=path))
        return None
    return Tiles(path, out, by_id, S)


# --------------------------------------------------------------------------------------------
# convert


def source_cities(src, layout: str) -> list:
    """The cities of a VIGOR or DReSS-D tree (the folders of its split folder)."""
    d = Path(src) / ("split_slice_loc" if layout == "dress-d" else "splits")
    if not d.is_dir():
        raise SlicecliError(f"no split folder (expected {d.name}/<City>/ for the {layout} layout)", path=d)
    cities = sorted(p.name for p in d.iterdir() if p.is_dir() and (Path(src) / p.name).is_dir())
    if not cities:
        raise SlicecliError("no city with both a split folder and a data folder", path=d)
    return cities


def _rel(p, base: Path) -> str:
    return os.path.relpath(Path(p).resolve(), base.resolve()) if p is not None else ""


def convert(src, out, *, layout: str, cities=None) -> list:
    """Write ``out/<City>/{queries,tiles}.csv`` (+ dataset.json) for each city of the ``layout``
    (``vigor`` | ``dress-d``) tree ``src`` (default: all of them); returns the table folders.
    Each folder is written whole or not at all (an existing one is replaced)."""
    from slicecli.atomic import atomic_dir
    from slicecli.datasets.layouts import check_layout

    if check_layout(layout) == "table":
        raise SlicecliError("--from: the source is already in the table layout (vigor | dress-d)")
    src, out = Path(src), Path(out)
    if out.resolve() == src.resolve():
        raise SlicecliError("--out must not be the source tree itself", path=out)
    done = []
    for city in cities or source_cities(src, layout):
        queries, tiles, settings = _city_tables(src, city, layout, out / city)
        with atomic_dir(out / city) as tmp:
            (tmp / QUERIES).write_text(queries, encoding="utf-8")
            (tmp / TILES).write_text(tiles, encoding="utf-8")
            (tmp / "dataset.json").write_text(json.dumps(settings, indent=2) + "\n", encoding="utf-8")
        done.append(out / city)
    return done


def _city_tables(src: Path, city: str, layout: str, dest: Path):
    """(queries.csv text, tiles.csv text, dataset.json dict) of one city."""
    from slicecli.datasets.layouts import get_layout
    from slicecli.formats import float_text

    lay = get_layout(layout)
    rows, info = {}, None
    for split, name in CONVERT_SPLITS:
        try:
            sp = lay.read_split(src, city, split, check_images=False)
        except SplitFileMissing:  # a tree without that split (a missing panorama or tile is an error)
            continue
        info = info or sp.info
        for q in sp.queries:
            if q.query_id in rows:
                continue
            rows[q.query_id] = [q.query_id, _rel(q.pano_path, dest), float_text(q.lat), float_text(q.lon),
                                float_text(q.heading_deg), _rel(q.depth_path, dest), name, q.positive.name,
                                float_text(q.positive.x - q.tile_shift[0]), float_text(q.positive.y - q.tile_shift[1])]
    if info is None:
        raise SlicecliError(f"city {city}: no split file found", path=src / city)
    ids, paths, lat, lon = lay.list_tiles(src, city)
    qbuf, tbuf = io.StringIO(), io.StringIO()
    qw, tw = csv.writer(qbuf, lineterminator="\n"), csv.writer(tbuf, lineterminator="\n")
    qw.writerow(QUERY_COLUMNS)
    qw.writerows(rows.values())
    if layout == "dress-d":
        from slicecli.datasets.dress import read_tl_pos, tile_geo

        tw.writerow(["id", "image", "tl_lat", "tl_lon", "br_lat", "br_lon", "meters_per_pixel"])
        for i, p in zip(ids, paths):
            tl_lon, tl_lat, br_lon, br_lat = read_tl_pos(Path(p).parent / "tl_pos.txt")
            mpp = tile_geo(Path(p).parent / "tl_pos.txt", tile_size_of(Path(p))).meters_per_pixel
            tw.writerow([i, _rel(p, dest)] + [float_text(v) for v in (tl_lat, tl_lon, br_lat, br_lon, mpp)])
    else:
        tw.writerow(["id", "image", "lat", "lon", "meters_per_pixel"])
        for i, p, la, lo in zip(ids, paths, lat, lon):
            tw.writerow([i, _rel(p, dest), float_text(la), float_text(lo), float_text(info.meters_per_pixel)])
    cam_h = float((info.meta or {}).get("camera_height_m", 2.5))
    if not math.isfinite(cam_h) or cam_h <= 0:
        raise SlicecliError(f"camera height {cam_h} in the city's meta.json is not > 0", path=src / city)
    return qbuf.getvalue(), tbuf.getvalue(), {"camera_height_m": cam_h, "depth_unit_m": info.depth_unit_m}
