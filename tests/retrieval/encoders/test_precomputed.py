"""The ``precomputed`` encoder: embeddings read from files."""
import numpy as np
import pytest

from slicecli.errors import SlicecliError
from slicecli.retrieval.encoders import make_encoder


def _write_pre(d, q, qids, t, tids):
    d.mkdir(parents=True, exist_ok=True)
    np.save(d / "queries.npy", np.asarray(q, np.float32))
    np.save(d / "tiles.npy", np.asarray(t, np.float32))
    (d / "query_ids.txt").write_text("\n".join(qids) + "\n")
    (d / "tile_ids.txt").write_text("\r\n".join(tids))
    return d


def test_precomputed_round_trip(tmp_path, rng):
    q = rng.normal(size=(3, 5))
    t = rng.normal(size=(4, 5))
    d = _write_pre(tmp_path / "emb", q, ["a", "b,40.0,-75.0,.jpg", "c"], t,
                   ["satellite_1_2.png", "satellite_3_4", "satellite_5_6.png", "satellite_7_8.png"])
    enc = make_encoder("precomputed", weights=d)
    assert enc.dim == 5 and enc.fingerprint().startswith("precomputed:dim=5:")
    got = enc.encode_queries(["x/c,1,2,.jpg", "x/b,40.0,-75.0,.jpg"])
    assert np.allclose(got, q[[2, 1]] / np.linalg.norm(q[[2, 1]], axis=1, keepdims=True), atol=1e-6)
    gt = enc.encode_tiles(["s/satellite_3_4.png", "s/satellite_1_2.png"])
    assert np.allclose(gt[0], t[1] / np.linalg.norm(t[1]), atol=1e-6)
    assert np.allclose(np.linalg.norm(gt, axis=1), 1.0)
    # the fingerprint follows the tile embeddings
    fp = enc.fingerprint()
    t[0, 0] += 1
    _write_pre(d, q, ["a", "b", "c"], t, ["satellite_1_2.png", "satellite_3_4", "satellite_5_6.png",
                                          "satellite_7_8.png"])
    assert make_encoder("precomputed", weights=d).fingerprint() != fp


def test_precomputed_errors(tmp_path, rng):
    with pytest.raises(SlicecliError, match="needs --weights"):
        make_encoder("precomputed")
    with pytest.raises(SlicecliError, match="missing query_ids.txt, tile_ids.txt"):
        d = tmp_path / "half"
        d.mkdir()
        np.save(d / "queries.npy", np.zeros((1, 2)))
        np.save(d / "tiles.npy", np.zeros((1, 2)))
        make_encoder("precomputed", weights=d)
    d = _write_pre(tmp_path / "cnt", rng.normal(size=(3, 4)), ["a", "b"], rng.normal(size=(2, 4)), ["t1", "t2"])
    with pytest.raises(SlicecliError, match=r"query_ids.txt: 2 ids but queries.npy has 3 rows"):
        make_encoder("precomputed", weights=d)
    d = _write_pre(tmp_path / "dim", rng.normal(size=(2, 4)), ["a", "b"], rng.normal(size=(2, 3)), ["t1", "t2"])
    with pytest.raises(SlicecliError, match="dim 4, tiles.npy has dim 3"):
        make_encoder("precomputed", weights=d)
    d = _write_pre(tmp_path / "dup", rng.normal(size=(2, 4)), ["a", "a"], rng.normal(size=(2, 4)), ["t1", "t2"])
    with pytest.raises(SlicecliError, match="duplicate id 'a' .lines 1 and 2"):
        make_encoder("precomputed", weights=d)
    z = rng.normal(size=(2, 4))
    z[1] = 0
    d = _write_pre(tmp_path / "zero", rng.normal(size=(2, 4)), ["a", "b"], z, ["t1", "t2"])
    with pytest.raises(SlicecliError, match="tiles.npy.*1 of 2 rows of tiles.npy are zero"):
        make_encoder("precomputed", weights=d)
    d = _write_pre(tmp_path / "ok", rng.normal(size=(2, 4)), ["a", "b"], rng.normal(size=(2, 4)), ["t1", "t2"])
    enc = make_encoder("precomputed", weights=d)
    with pytest.raises(SlicecliError, match=r"query_ids.txt: 1 of 2 queries have no embedding \(first: zz\)"):
        enc.encode_queries(["zz,1,2,.jpg", "a,1,2,.jpg"])
    with pytest.raises(SlicecliError, match="tile_ids.txt: 1 of 1 tiles"):
        enc.encode_tiles(["satellite_9_9.png"])
    (d / "tiles.npy").write_bytes(b"garbage")
    with pytest.raises(SlicecliError, match="tiles.npy: not a readable .npy"):
        make_encoder("precomputed", weights=d)
