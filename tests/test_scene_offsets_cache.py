"""The depth truth's per-slice offsets (:func:`slicecli.slicing.scene_offsets`) are computed once
per query and kept: a kept result must be the computed one, another depth (one pixel changed)
or other settings must not get it, and a caller changing the returned arrays must not change
what the next pair gets."""

import numpy as np

from slicecli import slicing
from slicecli.cache import LRU
from slicecli.slicing import SliceConf, scene_offsets


def depth_map(seed=0):
    rng = np.random.default_rng(seed)
    d = rng.uniform(2.0, 30.0, (64, 128)).astype(np.float32)
    d[:20] = 0  # sky
    return d


def test_kept_offsets_are_the_computed_ones(monkeypatch):
    monkeypatch.setattr(slicing, "scene_offsets_cache", LRU(2))
    conf = SliceConf(n=4, size=16)
    d = depth_map()
    fresh = slicing._scene_offsets(d, conf, 10.0, 0.0)
    first = scene_offsets(d, conf, 10.0)
    first[0][:] = 0.0  # a caller's change
    again = scene_offsets(d.copy(), conf, 10.0)
    for a, b in zip(again, fresh):
        assert np.array_equal(a, b, equal_nan=True)
    assert slicing.scene_offsets_cache.hits == 1 and slicing.scene_offsets_cache.misses == 1
    other = d.copy()
    other[40, 5] += 1.0
    for args in ((other, conf, 10.0), (d, conf, 11.0), (d, SliceConf(n=4, size=16, window_m=5.0), 10.0)):
        want = slicing._scene_offsets(*args, 0.0)
        got = scene_offsets(*args)
        for a, b in zip(got, want):
            assert np.array_equal(a, b, equal_nan=True)
    assert slicing.scene_offsets_cache.misses == 4
