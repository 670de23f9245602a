"""Dataset layouts behind one door: the layout of ``--root`` is detected (or forced), and every
stage gets the same :class:`slicecli.datasets.types.Split`; the layout's geometry is reached
through :func:`get_layout`.

``layout``: ``vigor`` | ``dress-d`` | ``table`` | None (detect: a folder with ``queries.csv``, or
holding one, is a table dataset; a ``split_slice_loc`` folder or a city with ``sat_img`` is
DReSS-D). The ``SLICECLI_LAYOUT`` environment variable forces it for every command
(``--layout`` on ``inspect`` and ``localize`` sets it).
"""

from __future__ import annotations

import os
from pathlib import Path

from slicecli.datasets.depth import load_depth  # noqa: F401  (re-exported: the datasets door)
from slicecli.errors import SlicecliError

LAYOUTS = ("vigor", "dress-d", "table")


def check_layout(name: str) -> str:
    """``name`` if it is one of :data:`LAYOUTS`, else a one-line SlicecliError."""
    if name not in LAYOUTS:
        raise SlicecliError(f"unknown dataset layout {name!r}; known: {', '.join(LAYOUTS)}")
    return name


def detect_layout(root, layout: str | None = None) -> str:
    """``layout`` (or ``SLICECLI_LAYOUT``) if given, else the layout ``root`` is laid out in."""
    layout = layout or os.environ.get("SLICECLI_LAYOUT") or None
    if layout is not None:
        return check_layout(layout)
    from slicecli.datasets.dress import is_dress
    from slicecli.datasets.table import is_table

    if is_table(root):
        return "table"
    return "dress-d" if is_dress(root) else "vigor"


def get_layout(name: str):
    """The layout object of ``name`` (``vigor`` | ``dress-d`` | ``table``): how its cities are
    read (``read_split``, ``list_tiles``), where a tile is (``tile_path``) and its geometry
    (``camera_pixel``, ``pair_meters_per_pixel``, ``pixel_latlon``, ``tile_centres``,
    ``scene_points``); see :class:`slicecli.datasets.vigor.VigorLayout`,
    :class:`slicecli.datasets.dress.DressLayout` and :class:`slicecli.datasets.table.TableLayout`."""
    name = check_layout(name)
    if name == "dress-d":
        from slicecli.datasets.dress import LAYOUT
    elif name == "table":
        from slicecli.datasets.table import LAYOUT
    else:
        from slicecli.datasets.vigor import LAYOUT
    return LAYOUT


def read_split(root, city, split="same_area_test", *, layout: str | None = None, **kw):
    """The split of ``city`` under ``root`` in its layout (see the module doc)."""
    return get_layout(detect_layout(root, layout)).read_split(root, city, split, **kw)


def tile_ids(root, city, layout: str | None = None):
    """Every reference tile of a city: ``(ids, paths, centre lat, centre lon)`` (VIGOR: the
    satellite list; DReSS-D: all ``sat_img`` tiles; table: tiles.csv)."""
    return get_layout(detect_layout(root, layout)).list_tiles(root, city)


def tile_centres(ref_ids, layout: str = "vigor", *, root=None, city=None, tile_size=None):
    """Tile-centre ``(lat, lon)``, each an ``(N,)`` float array (deg), of the reference ids
    ``ref_ids`` of a run: VIGOR from the names; DReSS-D (``root``, ``city`` and ``tile_size``
    px needed, as in a LOC.meta.json) through each tile's ``tl_pos.txt``."""
    return get_layout(layout).tile_centres(ref_ids, root=root, city=city, tile_size=tile_size)


def positive_half(layout: str):
    """Half the side (tile units) of the square about a tile's centre that holds the camera of
    every query whose positive the tile is, in ``layout`` (``vigor``: the central quarter, 0.25),
    or None where the layout defines no such square (``dress-d``: each query has its own tile;
    ``table``: the positive is the nearest centre, on a grid of the user's choosing)."""
    return get_layout(layout).positive_half


def write_ground_truth(split, out) -> Path:
    """One row per panorama of ``split`` (a :class:`slicecli.datasets.types.Split` of any layout):
    ``query_id,pano,positive,gt_x,gt_y,lat,lon,meters_per_pixel`` (``slicecli inspect``; the same
    columns for every layout, m/px per query); returns ``out``."""
    import csv
    import io

    from slicecli.atomic import atomic_open
    from slicecli.formats import float_text

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["query_id", "pano", "positive", "gt_x", "gt_y", "lat", "lon", "meters_per_pixel"])
    for q in split.queries:
        w.writerow([q.query_id, q.pano, q.positive.name, float_text(q.gt_x), float_text(q.gt_y), float_text(q.lat),
                    float_text(q.lon), float_text(q.meters_per_pixel or split.info.meters_per_pixel)])
    with atomic_open(out, "w", encoding="utf-8", newline="") as fh:
        fh.write(buf.getvalue())
    return Path(out)


class forced_layout:
    """``with forced_layout("dress-d"):`` every reader in the block takes that layout (None: no
    change); the previous setting comes back afterwards (commands run in-process stay apart)."""

    def __init__(self, layout: str | None):
        self.layout = layout if layout is None else check_layout(layout)

    def __enter__(self):
        self.old = os.environ.get("SLICECLI_LAYOUT")
        if self.layout is not None:
            os.environ["SLICECLI_LAYOUT"] = self.layout
        return self

    def __exit__(self, *exc):
        if self.layout is not None:
            if self.old is None:
                os.environ.pop("SLICECLI_LAYOUT", None)
            else:
                os.environ["SLICECLI_LAYOUT"] = self.old
        return False
