"""A worker decodes and rolls a query's panorama once for all its candidate tiles
(``state["panoramas"]``) and keeps the tiles it decoded (``state["tiles"]``): the records must be
those of a worker that decodes every image for every pair, and the kept images are frozen, so no
pair can change what the next one sees."""

from pathlib import Path

import numpy as np
import pytest

from slicecli.datasets import read_split
from slicecli.localize import ImageLocalizeConf
from slicecli.localize.pairs import Pair
from slicecli.localize.worker import init_worker, make_task, process_batch

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"


def test_kept_panoramas_and_tiles_give_the_records_of_decoding_each_pair():
    sp = read_split(SAMPLE, "SynthB", "same_area_test")
    qs = sp.queries[:3]
    # one query, four candidates: three tiles, the first twice
    tiles = [t.positive for t in qs] + [qs[0].positive]
    tasks = [make_task(Pair(qs[0], t.name, t.path), sp.info, 2.5) for t in tiles]
    # bev reads the tiles (the oracle does not) and keys its own caches by content
    conf = ImageLocalizeConf(estimator="bev", rotation_noise=45.0).to_dict()
    kept = init_worker(conf, sp.info)
    plain = {k: v for k, v in init_worker(conf, sp.info).items() if k not in ("panoramas", "tiles")}
    got, want = process_batch(kept, tasks), process_batch(plain, tasks)
    for g, w in zip(got, want):
        assert {k: v for k, v in g.items() if k != "seconds"} == {k: v for k, v in w.items() if k != "seconds"}
    lru, tl = kept["panoramas"], kept["tiles"]
    assert (lru.misses, lru.hits) == (1, 3) and (tl.misses, tl.hits) == (3, 1)
    from slicecli.images import read_image
    from slicecli.localize.conf import rotation_for
    from slicecli.slicing import roll_panorama

    rot = rotation_for(qs[0].query_id, ImageLocalizeConf.from_dict(conf), None)
    ((pano, heading),) = [lru.get((str(qs[0].pano_path), rot), lambda: None)]
    want_pano, want_heading = roll_panorama(read_image(qs[0].pano_path, "panorama"), rot)
    assert np.array_equal(pano, want_pano) and heading == want_heading
    # the kept images are frozen: no pair (or estimator) can change what the next pair sees
    for img in (pano, tl.get(str(tiles[0].path), lambda: None)):
        with pytest.raises(ValueError):
            img[0, 0, 0] = 1
