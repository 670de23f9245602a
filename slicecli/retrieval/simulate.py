"""Simulated retrieval embeddings of a chosen quality, for studies without a trained encoder.

The validation study asks what Slice-Loc does with the references a retrieval model returns.
Where no model of realistic quality is at hand (the training-free ``polar`` encoder reaches
R@1 ~1 % on a 2-km synthetic city, Sample4Geo ~61 % on VIGOR Chicago), this writes a
``precomputed`` encoder directory whose R@1 is set by construction: random unit tile
embeddings, and each query's embedding its positive tile's plus Gaussian noise, the noise level
found by bisection to hit ``target_r1``. Wrong top-1 tiles are then drawn from the whole city
(no look-alike structure), so GPS gating removes more of them than it would for a real model:
read results obtained with it as "given a retrieval of this R@1", not as a model's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def simulate(root, city, split, out_dir, *, target_r1: float = 0.6, dim: int = 64, seed: int = 0) -> dict:
    """Write queries.npy, query_ids.txt, tiles.npy, tile_ids.txt under ``out_dir``.

    Returns ``{"noise": sigma, "r1": achieved R@1 in [0, 1]}``.
    """
    from slicecli.datasets.vigor import read_satellite_list, read_split
    from slicecli.errors import SlicecliError

    if not 0.0 < target_r1 < 1.0:
        raise SlicecliError(f"target R@1 must be in (0, 1), got {target_r1}")
    sp = read_split(root, city, split, check_images=False)
    tiles = list(dict.fromkeys(read_satellite_list(root, city)))
    index = {t: i for i, t in enumerate(tiles)}
    pos = np.array([index[q.positive.name] for q in sp.queries])
    rng = np.random.default_rng(seed)
    T = rng.normal(size=(len(tiles), dim)).astype(np.float32)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    eps = rng.normal(size=(len(pos), dim)).astype(np.float32)

    def queries(sigma):
        Q = T[pos] + sigma * eps
        return Q / np.linalg.norm(Q, axis=1, keepdims=True)

    def r1(sigma):
        S = queries(sigma) @ T.T
        return float(np.mean(S.argmax(axis=1) == pos))

    lo, hi = 0.0, 4.0
    for _ in range(40):  # R@1 falls monotonically (in expectation) with the noise
        mid = 0.5 * (lo + hi)
        if r1(mid) > target_r1:
            lo = mid
        else:
            hi = mid
    sigma = 0.5 * (lo + hi)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    np.save(out / "queries.npy", queries(sigma))
    np.save(out / "tiles.npy", T)
    (out / "query_ids.txt").write_text("".join(q.query_id + "\n" for q in sp.queries))
    (out / "tile_ids.txt").write_text("".join(t + "\n" for t in tiles))
    return {"noise": sigma, "r1": r1(sigma)}
