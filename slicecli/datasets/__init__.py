"""Dataset readers behind one door (:mod:`.layouts`): the layout of ``--root`` is detected (or
forced), and every stage gets the same :class:`slicecli.datasets.types.Split`.

* :mod:`slicecli.datasets.types`    the shared types (Split, Query, TileRef, CityInfo)
* :mod:`slicecli.datasets.layouts`  detection, the readers by layout, each layout's geometry
* :mod:`slicecli.datasets.vigor`    the VIGOR layout (real and synthetic)
* :mod:`slicecli.datasets.dress`    the DReSS-D layout (the Slice-Loc paper's dataset)
* :mod:`slicecli.datasets.table`    the table layout (any dataset as queries.csv + tiles.csv)

``layout``: ``vigor`` | ``dress-d`` | ``table`` | None (detect: a folder holding ``queries.csv``
is a table dataset; a ``split_slice_loc`` folder or a city with ``sat_img`` is DReSS-D). The ``SLICECLI_LAYOUT`` environment variable forces it for every command
(``--layout`` on ``inspect`` and ``localize`` sets it).
"""

from slicecli.datasets.types import CENTRAL_QUARTER_HALF, evaluated_tile, square_distance
from slicecli.datasets.layouts import (LAYOUTS, check_layout, detect_layout, forced_layout, get_layout, load_depth,
                                       positive_half, read_split, tile_centres, tile_ids,
                                       write_ground_truth)

__all__ = ["CENTRAL_QUARTER_HALF", "LAYOUTS", "check_layout", "detect_layout", "evaluated_tile", "forced_layout", "get_layout", "load_depth", "positive_half", "read_split",
           "square_distance", "tile_centres", "tile_ids", "write_ground_truth"]
