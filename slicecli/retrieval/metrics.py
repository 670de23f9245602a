"""Retrieval metrics as Sample4Geo computes them on VIGOR (SPEC section 6).

For a query with similarity ``s_j`` to every tile ``j`` and positive tile ``p``:

* ``rank`` = the number of tiles with ``s_j > s_p`` (strictly greater; ties count for the
  positive). 0 = the positive is first.
* R@k = share of queries with ``rank < k``; R@1% uses ``k = max(1, n_tiles // 100)``.
* hit rate = share of queries where no tile other than the semi-positives scores strictly above
  the positive (``rank`` computed with the semi-positives left out).

The ranks are computed in chunks of queries (:func:`positive_ranks`), so the queries x tiles
similarity matrix never exists as a whole: memory is ``chunk x n_tiles`` floats.
"""

from __future__ import annotations

import numpy as np

RECALL_KS = (1, 5, 10)


def one_percent_k(n_tiles: int) -> int:
    """k of R@1%: ``n_tiles // 100``, at least 1."""
    return max(1, int(n_tiles) // 100)


def positive_ranks(q_emb, t_emb, positive, semi_positives=None, *, chunk: int = 1024,
                   candidates=None, transform=None):
    """Rank of the positive and the hit-rate rank, per query, in one chunked pass.

    q_emb: (N, D) float32; t_emb: (M, D) float32; positive: (N,) tile index (or -1 when the
    query's positive is not in the database: rank = M, never a hit); semi_positives: (N, S)
    tile indices, -1 = none (padding). candidates: optional (N, M) -> bool callable
    ``candidates(rows) -> (len(rows), M) bool`` restricting each query's database (GPS
    ``restrict``); tiles outside it never count, and a positive outside it gets rank = M.
    transform: optional map of each (c, M) float32 score block to the scores ranked (the
    neighbour lift, :func:`slicecli.retrieval.neighbours.lift`), the search's own.

    Returns ``(rank, rank_hit)``, two (N,) int64 arrays: tiles scoring strictly above the
    positive, and the same without the semi-positives. Scores are computed by the same float32
    matrix product for the positive and the others, so ties are exact.
    """
    q_emb = np.ascontiguousarray(q_emb, dtype=np.float32)
    t_emb = np.ascontiguousarray(t_emb, dtype=np.float32)
    positive = np.asarray(positive, dtype=np.int64)
    n, m = len(q_emb), len(t_emb)
    semi = (np.full((n, 0), -1, np.int64) if semi_positives is None
            else np.asarray(semi_positives, dtype=np.int64).reshape(n, -1))
    rank = np.empty(n, np.int64)
    rank_hit = np.empty(n, np.int64)
    chunk = max(1, int(chunk))
    for a in range(0, n, chunk):
        b = min(n, a + chunk)
        rows = np.arange(a, b)
        s = q_emb[a:b] @ t_emb.T  # (c, M): the only O(M) buffer
        if transform is not None:
            s = transform(s)
        pos = positive[a:b]
        valid = pos >= 0
        gt = np.where(valid, s[np.arange(b - a), np.clip(pos, 0, None)], np.inf)
        above = s > gt[:, None]
        if candidates is not None:
            mask = candidates(rows)
            above &= mask
            inside = mask[np.arange(b - a), np.clip(pos, 0, None)]
            valid &= inside
        r = above.sum(axis=1)
        sp = semi[a:b]
        if sp.shape[1]:
            ii = np.broadcast_to(np.arange(b - a)[:, None], sp.shape)
            ok = (sp >= 0) & (sp != pos[:, None])  # a semi-positive never masks the positive itself
            above[ii[ok], sp[ok]] = False  # duplicates in a row are harmless here
            rh = above.sum(axis=1)
        else:
            rh = r
        rank[a:b] = np.where(valid, r, m)
        rank_hit[a:b] = np.where(valid, rh, m)
    return rank, rank_hit


def recall_metrics(rank, rank_hit, n_tiles: int) -> dict:
    """R@1/5/10/1% and hit rate (percent) from :func:`positive_ranks` output."""
    rank = np.asarray(rank)
    rank_hit = np.asarray(rank_hit)
    n = len(rank)
    k1p = one_percent_k(n_tiles)

    def pct(x):
        return float(100.0 * np.mean(x)) if n else float("nan")

    out = {f"R@{k}": pct(rank < k) for k in RECALL_KS}
    out["R@1%"] = pct(rank < k1p)
    out["R@1%_k"] = k1p
    out["hit_rate"] = pct(rank_hit < 1)
    out["queries"] = int(n)
    out["tiles"] = int(n_tiles)
    return out


def metrics_from_scores(scores, positive, semi_positives=None) -> dict:
    """Reference implementation on a full (N, M) score matrix (tests, small data only)."""
    scores = np.asarray(scores, dtype=np.float64)
    n, m = scores.shape
    rank = np.empty(n, np.int64)
    rank_hit = np.empty(n, np.int64)
    for i in range(n):
        gt = scores[i, positive[i]]
        above = scores[i] > gt
        rank[i] = above.sum()
        if semi_positives is not None:
            for j in set(int(j) for j in np.atleast_1d(semi_positives[i]) if j >= 0 and j != positive[i]):
                above[j] = False
        rank_hit[i] = above.sum()
    return recall_metrics(rank, rank_hit, m)
