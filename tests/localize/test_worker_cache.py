"""A worker decodes a query's panorama once for all its candidate tiles (``state["panoramas"]``):
the records must be those of a worker that decodes it for every pair, and a pair's roll must not
reach the kept panorama (each pair rolls its own copy)."""

from pathlib import Path

import numpy as np

from slicecli.datasets import read_split
from slicecli.localize import ImageLocalizeConf
from slicecli.localize.pairs import Pair
from slicecli.localize.worker import init_worker, make_task, process_batch

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"


def test_kept_panoramas_give_the_records_of_decoding_each_pair():
    sp = read_split(SAMPLE, "SynthB", "same_area_test")
    qs = sp.queries[:3]
    tasks = [make_task(Pair(qs[0], t.positive.name, t.positive.path), sp.info, 2.5) for t in qs]
    conf = ImageLocalizeConf(estimator="oracle", rotation_noise=45.0).to_dict()
    kept = init_worker(conf, sp.info)
    plain = {k: v for k, v in init_worker(conf, sp.info).items() if k != "panoramas"}
    got, want = process_batch(kept, tasks), process_batch(plain, tasks)
    for g, w in zip(got, want):
        assert {k: v for k, v in g.items() if k != "seconds"} == {k: v for k, v in w.items() if k != "seconds"}
    lru = kept["panoramas"]
    assert lru.misses == 1 and lru.hits == 2
    from slicecli.images import read_image

    (pano,) = [lru.get(str(qs[0].pano_path), lambda: None)]
    assert np.array_equal(pano, read_image(qs[0].pano_path, "panorama"))  # not rolled in place
