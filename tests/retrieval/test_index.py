import json

import numpy as np
import pytest

from slicecli.errors import SlicecliError
from slicecli.retrieval.index import (build_index, index_vectors, open_index, save_index, search_chunked,
                                      sidecar_path)


def _unit(rng, n, d):
    x = rng.normal(size=(n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_flat_chunked_search_equals_brute_force(rng):
    t = _unit(rng, 300, 8)
    q = _unit(rng, 41, 8)
    idx = build_index(t, "flat")
    s1, i1 = search_chunked(idx, q, 5, chunk=4)
    s0, i0 = search_chunked(idx, q, 5, chunk=1000)
    assert (i1 == i0).all() and np.allclose(s1, s0)
    full = q @ t.T
    assert (i0[:, 0] == full.argmax(1)).all()
    assert np.allclose(s0[:, 0], full.max(1), atol=1e-5)


def test_topk_larger_than_database_is_padded(rng):
    idx = build_index(_unit(rng, 3, 4), "flat")
    s, i = search_chunked(idx, _unit(rng, 2, 4), 5)
    assert (i[:, 3:] == -1).all() and np.isneginf(s[:, 3:]).all() and (i[:, :3] >= 0).all()


@pytest.mark.parametrize("kind", ["ivf", "hnsw"])
def test_approximate_indexes_find_exact_copies(rng, kind):
    t = _unit(rng, 500, 16)
    idx = build_index(t, kind, nprobe=64)
    _, i = search_chunked(idx, t[:50], 1)
    assert (i[:, 0] == np.arange(50)).mean() >= 0.95
    assert np.allclose(index_vectors(idx), t, atol=1e-6)


def test_save_reuse_and_mismatch(tmp_path, rng):
    t = _unit(rng, 20, 6)
    ids = [f"satellite_{i}_0.png" for i in range(20)]
    p = tmp_path / "tiles.faiss"
    assert open_index(p, fingerprint="enc-a", dim=6, tile_ids=ids, index_type="flat") is None
    save_index(build_index(t), p, fingerprint="enc-a", tile_ids=ids, index_type="flat")
    meta = json.loads(sidecar_path(p).read_text())
    assert meta["dim"] == 6 and meta["tile_ids"] == ids and meta["fingerprint"] == "enc-a"
    idx = open_index(p, fingerprint="enc-a", dim=6, tile_ids=ids, index_type="flat")
    assert np.allclose(index_vectors(idx), t)
    before = p.read_bytes()
    with pytest.raises(SlicecliError, match="built with encoder 'enc-a' .dim 6.*enc-b.*delete it"):
        open_index(p, fingerprint="enc-b", dim=6, tile_ids=ids, index_type="flat")
    with pytest.raises(SlicecliError, match="dim 6.*dim 8"):
        open_index(p, fingerprint="enc-a", dim=8, tile_ids=ids, index_type="flat")
    with pytest.raises(SlicecliError, match="another tile list"):
        open_index(p, fingerprint="enc-a", dim=6, tile_ids=ids[:-1], index_type="flat")
    with pytest.raises(SlicecliError, match="type 'flat'"):
        open_index(p, fingerprint="enc-a", dim=6, tile_ids=ids, index_type="hnsw")
    assert p.read_bytes() == before  # never overwritten


def test_missing_or_bad_sidecar(tmp_path, rng):
    p = tmp_path / "x.faiss"
    save_index(build_index(_unit(rng, 4, 3)), p, fingerprint="f", tile_ids=list("abcd"), index_type="flat")
    sidecar_path(p).write_text("{not json")
    with pytest.raises(SlicecliError, match="not valid JSON"):
        open_index(p, fingerprint="f", dim=3, tile_ids=list("abcd"), index_type="flat")
    sidecar_path(p).unlink()
    with pytest.raises(SlicecliError, match="no sidecar"):
        open_index(p, fingerprint="f", dim=3, tile_ids=list("abcd"), index_type="flat")
