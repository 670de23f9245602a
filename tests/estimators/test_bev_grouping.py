"""bev's grouping by query (:meth:`BevEstimator.run_many`) and its caches: on the sample, three
queries with three candidate tiles each, one tile a candidate of all three, the pairs handed
over interleaved (query by query would hide a grouping that mixes queries up). Every number
must be the pair-by-pair one (a fresh estimator per pair: nothing cached from another pair),
exactly: a cached entry is what the pair would have computed, so any difference is a cache
that returned another query's or another tile's work."""

from pathlib import Path

import numpy as np
import pytest

from slicecli.datasets import read_split
from slicecli.estimators import PairInput
from slicecli.estimators.bev import BevConf, BevEstimator
from slicecli.images import read_image
from slicecli.slicing import SliceConf

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"


def sample_items():
    """9 pairs, interleaved by tile: query j's candidates are tile 0 (shared) and tiles j+1, j+2
    (tile 2 is a candidate of queries 0 and 1, tile 3 of queries 1 and 2)."""
    sp = read_split(SAMPLE, "SynthB", "same_area_test")
    cam_h = float((sp.info.meta or {}).get("camera_height_m", 2.5))
    qs = sp.queries[:3]
    tiles = [q.positive for q in sp.queries[:5]]
    cand = [[0, j + 1, j + 2] for j in range(3)]
    return [PairInput(q.query_id, tiles[t].name, read_image(q.pano_path, "panorama"), read_image(tiles[t].path, "tile"),
                      sp.info.meters_per_pixel, cam_h, (q.heading_deg + 30.0) % 360.0, 50.0, SliceConf())
            for r in range(3) for q, c in zip(qs, cand) for t in [c[r]]]


def same(a, b):
    """Every output of two (SlicePoses, SingleShot) results, exactly."""
    (pa, sa), (pb, sb) = a, b
    for k in ("xy", "heading", "score"):
        assert np.array_equal(getattr(pa, k), getattr(pb, k)), k
    assert pa.extra.keys() == pb.extra.keys()
    for k in pa.extra:
        assert np.array_equal(pa.extra[k], pb.extra[k]), k
    assert (sa.x, sa.y, sa.heading, sa.score) == (sb.x, sb.y, sb.heading, sb.score)


def check_grouping(make):
    """``make(tile_cache, query_cache)`` -> an estimator; grouped and cached runs against fresh ones."""
    items = sample_items()
    ref = [make(64, 2).run(it) for it in items]
    big = make(64, 2)
    for got, want in zip(big.run_many(items), ref):
        same(got, want)
    assert big.queries.misses == 3 and big.tiles.misses == 5  # each query's and tile's work done once
    assert big.tiles.hits == 4 and big.queries.hits == 0
    tiny = make(1, 1)  # holds one tile and one query: the interleaved order evicts at every pair
    for got, want in zip([tiny.run(it) for it in items], ref):
        same(got, want)
    # tiles in the order 0 0 0 1 2 3 2 3 4: only the repeats of tile 0 hit; no query repeats next
    assert len(tiny.tiles) == 1 and tiny.tiles.misses == 7 and tiny.queries.misses == 9
    grouped = make(1, 1)
    for got, want in zip(grouped.run_many(items), ref):
        same(got, want)
    assert grouped.queries.misses == 3 and grouped.tiles.misses == 9  # by query: tiles 0 1 2, 0 2 3, 0 3 4


def test_bev_grouped_and_cached_runs_equal_pair_by_pair():
    def make(tiles, queries):
        cls = type("Sized", (BevEstimator,), {"TILE_CACHE": tiles, "QUERY_CACHE": queries})
        return cls(BevConf())

    check_grouping(make)


def test_pairs_without_images_are_one_error():
    from slicecli.errors import SlicecliError

    it = sample_items()[0]
    it.tile = None
    with pytest.raises(SlicecliError, match="needs the panorama and the tile"):
        BevEstimator(BevConf()).run(it)


def test_bev_net_grouped_and_cached_runs_equal_pair_by_pair():
    """The same for bev-net with the shipped model: its spectra are contracted by a matrix
    product per tile, so a tile's numbers must not depend on the other tiles either; the
    no-match draws are per (query, ref) pair."""
    torch = pytest.importorskip("torch")
    from slicecli.learned.bevnet.estimator import BevNetEstimator
    from slicecli.learned.bevnet.model import load_bevnet

    model, _ = load_bevnet(SAMPLE.parents[0] / "models" / "bev_net.pt")

    def make(tiles, queries):
        cls = type("Sized", (BevNetEstimator,), {"TILE_CACHE": tiles, "QUERY_CACHE": queries})
        return cls.from_model(model)

    n = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny convolutions: torch's threads spin on a busy machine (tests/learned/conftest.py)
    try:
        check_grouping(make)
    finally:
        torch.set_num_threads(n)


def test_a_query_keeps_its_spectra_for_a_few_fft_sizes_and_remakes_them_the_same():
    """A query's spectra are kept per FFT size (tiles of other sizes or m/px: DReSS-D) for the
    last three sizes; one pushed out and asked for again is the same array of numbers."""
    from slicecli.estimators.bev import BevMatcher

    it = sample_items()[0]
    est = BevEstimator(BevConf())
    m = BevMatcher(est.conf, it.meters_per_pixel, it.cam_height_m)
    tm = m.pano_template(it.pano)
    qs = m.search(tm, np.zeros(1), it.prior_heading, it.window_deg)
    first = qs.spectra(112)
    assert qs.spectra(112) is first
    for n in (120, 125, 128):
        qs.spectra(n)
    again = qs.spectra(112)
    assert again is not first and np.array_equal(again, first)
