"""Dataset readers behind one door: the layout of ``--root`` is detected (or forced), and every
stage gets the same :class:`slicecli.datasets.vigor.Split`.

* :mod:`slicecli.datasets.vigor`  the VIGOR layout (real and synthetic)
* :mod:`slicecli.datasets.dress`  the DReSS-D layout (the Slice-Loc paper's dataset)

``layout``: ``vigor`` | ``dress-d`` | None (detect: a ``split_slice_loc`` folder or a city with
``sat_img`` is DReSS-D). The ``SLICECLI_LAYOUT`` environment variable forces it for every command
(``--layout`` on ``inspect`` and ``localize`` sets it).
"""

from __future__ import annotations

import os
from pathlib import Path

from slicecli.errors import SlicecliError

LAYOUTS = ("vigor", "dress-d")


def detect_layout(root, layout: str | None = None) -> str:
    layout = layout or os.environ.get("SLICECLI_LAYOUT") or None
    if layout is not None:
        if layout not in LAYOUTS:
            raise SlicecliError(f"unknown dataset layout {layout!r}; known: {', '.join(LAYOUTS)}")
        return layout
    from slicecli.datasets.dress import is_dress

    return "dress-d" if is_dress(root) else "vigor"


def read_split(root, city, split="same_area_test", *, layout: str | None = None, **kw):
    """The split of ``city`` under ``root`` in its layout (see the module doc)."""
    if detect_layout(root, layout) == "dress-d":
        from slicecli.datasets.dress import read_split as rs
    else:
        from slicecli.datasets.vigor import read_split as rs
    return rs(root, city, split, **kw)


def load_depth(path, unit_m: float = 0.01, shape=None):
    """(H, W) float32 range along each ray (m), 0 = none: a DReSS-D ``.depthmap.jpg`` (upsampled
    to ``shape``) or a VIGOR-layout 16-bit PNG / ``.npy``."""
    if str(path).endswith(".depthmap.jpg"):
        from slicecli.datasets.dress import load_depth as ld

        return ld(path, shape)
    from slicecli.datasets.vigor import load_depth as lv

    return lv(path, unit_m)


def tile_ids(root, city, layout: str | None = None):
    """Every reference tile of a city: ``(ids, paths, centre lat, centre lon)`` (VIGOR: the
    satellite list; DReSS-D: all ``sat_img`` tiles)."""
    import numpy as np

    if detect_layout(root, layout) == "dress-d":
        from slicecli.datasets.dress import list_tiles

        return list_tiles(root, city)
    from slicecli.datasets.vigor import parse_tile_name, read_satellite_list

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


class forced_layout:
    """``with forced_layout("dress-d"):`` every reader in the block takes that layout (None: no
    change); the previous setting comes back afterwards (commands run in-process stay apart)."""

    def __init__(self, layout: str | None):
        if layout is not None and layout not in LAYOUTS:
            raise SlicecliError(f"unknown dataset layout {layout!r}; known: {', '.join(LAYOUTS)}")
        self.layout = layout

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
