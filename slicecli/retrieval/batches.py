"""Training batches of the retrieval encoder: Sample4Geo's GPS-sampled batches and its dynamic
similarity sampling (DSS) of hard negatives mined from the current model, with one rule that
keeps every batch free of false negatives. Pure numpy, no torch, no I/O.

**The rule.** In a batch of (panorama, positive tile) pairs the InfoNCE loss treats every other
pair's tile as a negative of each query. So no two queries of a batch may share a positive, and
(with ``semi``) no query's positive may be another query's semi-positive (a tile that also holds
its camera; VIGOR's layout lists up to three): such a tile is not a negative. Extra mined tiles
(``extra`` > 0: tiles that are no training pair's positive still make negatives, e.g. most tiles
of a large city) obey the same rule: never a batch member's positive or semi-positive.

**GPS sampling** (:func:`make_batches` with ``near``): a random unused seed query, then its
geographically nearest unused queries (:func:`gps_neighbours`), until the batch is full.

**DSS** (:func:`dss_batches`, Sample4Geo's ``shuffle(sim_dict, neighbour_select,
neighbour_range)``): :func:`hard_tiles` lists per query the ``range`` tiles the current model
finds most similar to it, its positive and semi-positives left out; a seed query brings the
queries whose positives are half of ``select`` of them taken nearest first and half drawn at
random from the rest of the range (Sample4Geo's near / far split), so the batch holds the
tiles the model confuses with the seed's. A mined tile that is no available query's positive
becomes an extra negative while the batch has room for extras.
"""

from __future__ import annotations

import numpy as np

from slicecli.errors import SlicecliError

NEAR_BLOCK = 512  # query rows per block of the neighbour search: (512, n) float64 distances
MINE_BLOCK = 1024  # query rows per block of the similarity search: (1024, tiles) float32


def gps_neighbours(xy: np.ndarray, k: int, block: int = NEAR_BLOCK) -> np.ndarray:
    """(n, min(k, n - 1)) int64: row i lists the queries nearest to query i (``xy`` (n, 2), m),
    nearest first, ties in index order, the first of the sorted row (query i itself) left out:
    exactly ``np.argsort(D, axis=1, kind="stable")[:, 1:k + 1]`` of the full (n, n) distance
    matrix D, but in row blocks (memory O(block n), not O(n^2): the dense version peaked at 17.8 GiB
    for 24,000 queries) and selecting the k + 1 smallest per row instead of sorting whole rows."""
    xy = np.asarray(xy, np.float64)
    if not np.isfinite(xy).all():
        raise SlicecliError("a query position is not finite (GPS sampling needs every query's lat/lon)")
    n = len(xy)
    m = max(min(int(k), n - 1), 0) + 1  # the k nearest plus the row's first entry (itself)
    out = np.empty((n, m - 1), np.int64)
    for a in range(0, n, block):
        b = min(n, a + block)
        d = np.hypot(xy[a:b, None, 0] - xy[None, :, 0], xy[a:b, None, 1] - xy[None, :, 1])
        # the m-th smallest distance per row; every entry up to it (ties included) is a candidate
        thr = np.partition(d, m - 1, axis=1)[:, m - 1] if m < n else d.max(axis=1)
        rows, cols = np.nonzero(d <= thr[:, None])
        order = np.lexsort((cols, d[rows, cols], rows))  # by row, then distance, then index (= stable)
        rows, cols = rows[order], cols[order]
        start = np.searchsorted(rows, np.arange(b - a))
        out[a:b] = cols[start[:, None] + np.arange(1, m)]
    return out


def hard_tiles(q_emb: np.ndarray, t_emb: np.ndarray, positive: np.ndarray, semi: np.ndarray | None, k: int,
               block: int = MINE_BLOCK) -> np.ndarray:
    """(n, min(k, M - 3)) int64: per query (``q_emb`` (n, D)) the tiles (``t_emb`` (M, D)) of
    highest inner product, most similar first, ties in index order, never its ``positive`` (n,)
    nor one of its ``semi`` (n, S) semi-positives (-1 = none). Exactly a stable sort of each row's
    similarities with those tiles removed, computed in row blocks (memory O(block M))."""
    q_emb, t_emb = np.asarray(q_emb, np.float32), np.asarray(t_emb, np.float32)
    n, M = len(q_emb), len(t_emb)
    positive = np.asarray(positive, np.int64)
    semi = np.full((n, 0), -1, np.int64) if semi is None else np.asarray(semi, np.int64)
    k = max(0, min(int(k), M - 1 - semi.shape[1]))  # rows always have k allowed tiles
    out = np.empty((n, k), np.int64)
    for a in range(0, n, block):
        b = min(n, a + block)
        s = q_emb[a:b] @ t_emb.T
        r = np.arange(b - a)
        s[r, positive[a:b]] = -np.inf
        for c in range(semi.shape[1]):
            ok = semi[a:b, c] >= 0
            s[r[ok], semi[a:b, c][ok]] = -np.inf
        # the k largest with their ties at the k-th value, then sorted by (-similarity, index)
        kth = -np.partition(-s, k - 1, axis=1)[:, k - 1] if 0 < k < M else np.full(b - a, -np.inf, np.float32)
        rows, cols = np.nonzero(s >= kth[:, None]) if k else (np.zeros(0, np.int64), np.zeros(0, np.int64))
        order = np.lexsort((cols, -s[rows, cols], rows))
        rows, cols = rows[order], cols[order]
        start = np.searchsorted(rows, r)
        out[a:b] = cols[start[:, None] + np.arange(k)]
    return out


class _Batch:
    """The batch being filled, with the rule of the module doc: ``fits(j)`` says whether query j
    (unused) may join, ``fits_extra(t)`` whether tile t may join as an extra negative."""

    def __init__(self, positive, semi, used):
        self.pos, self.semi, self.used = positive, semi, used
        self.reset()

    def reset(self):
        self.queries, self.extras = [], []
        self.claimed = set()  # positives and semi-positives of the members: no other pair's tile
        self.taken = set()  # tiles in the batch (members' positives, extras): no member's semi-positive

    def own(self, j) -> set:
        return {int(t) for t in self.semi[j] if t >= 0} if self.semi is not None else set()

    def fits(self, j) -> bool:
        p = int(self.pos[j])
        return not self.used[j] and p not in self.claimed and not (self.own(j) & self.taken) and p not in self.taken

    def add(self, j):
        p = int(self.pos[j])
        self.used[j] = True
        self.queries.append(int(j))
        self.claimed |= {p} | self.own(j)
        self.taken.add(p)

    def fits_extra(self, t) -> bool:
        return int(t) not in self.claimed and int(t) not in self.taken

    def add_extra(self, t):
        self.extras.append(int(t))
        self.taken.add(int(t))


def make_batches(n: int, batch_size: int, rng, *, positives=None, xy=None, neighbours: int = 0,
                 near: np.ndarray | None = None, semi: np.ndarray | None = None) -> list:
    """Index batches of one epoch, each of >= 2 queries (a single leftover query is dropped:
    InfoNCE needs a negative).

    positives: (n,) positive-tile ids; two queries with the same positive never share a batch;
    ``semi`` (n, S) semi-positive tile ids (-1 = none): nor a query and another's semi-positive.
    xy: (n, 2) local metric positions (m); with ``neighbours`` > 0 (GPS sampling) a batch is
    filled from a random unused seed query's ``neighbours`` nearest unused queries before the
    next seed is drawn. ``near``: those neighbours already computed (:func:`gps_neighbours`; they
    do not change between epochs).
    """
    order = [int(i) for i in rng.permutation(n)]
    pos = np.arange(n) if positives is None else np.asarray(positives)
    if near is None and xy is not None and neighbours > 0:
        near = gps_neighbours(xy, neighbours)
    used = np.zeros(n, bool)
    cur = _Batch(pos, semi, used)
    batches = []
    for s in order:
        if not cur.fits(s):
            continue  # used, or in conflict with the batch: a later batch takes it
        cur.add(s)
        if near is not None:
            for j in near[s]:
                if len(cur.queries) >= batch_size:
                    break
                if cur.fits(int(j)):
                    cur.add(int(j))
        if len(cur.queries) >= batch_size:
            batches.append(cur.queries)
            cur.reset()
    return batches + _rest(order, batch_size, cur, used)


def _rest(order, batch_size, cur, used, extras: list | None = None) -> list:
    """The queries left out by the rule: batches of their own, after the batch being filled
    (``extras``: collect each batch's extra tiles there)."""
    batches = []

    def flush():
        if len(cur.queries) >= 2:
            batches.append(cur.queries)
            if extras is not None:
                extras.append(cur.extras)
        cur.reset()

    for i in order:
        if used[i]:
            continue
        if len(cur.queries) >= batch_size or not cur.fits(i):
            flush()
        cur.add(i)
    flush()
    return batches


def dss_batches(n: int, batch_size: int, rng, *, positives: np.ndarray, hard: np.ndarray,
                select: int, semi: np.ndarray | None = None, extra: int = 0) -> tuple:
    """(batches, extras) of one DSS epoch: ``batches`` lists of query indices (each >= 2),
    ``extras`` per batch the extra negative tiles (at most ``extra``).

    ``hard`` (n, R): per query its mined tiles (:func:`hard_tiles`), most similar first; a seed
    takes ``select // 2`` from the front and ``select - select // 2`` drawn from the rest of the
    row (``rng``), and for each such tile the first unused query with that positive that fits
    the batch, else the tile as an extra negative (room and the rule permitting). ``positives``
    (n,), ``semi`` (n, S): as :func:`make_batches`."""
    pos = np.asarray(positives, np.int64)
    hard = np.asarray(hard, np.int64)
    by_tile: dict = {}
    for j in np.argsort(pos, kind="stable"):
        by_tile.setdefault(int(pos[j]), []).append(int(j))
    order = [int(i) for i in rng.permutation(n)]
    used = np.zeros(n, bool)
    cur = _Batch(pos, semi, used)
    batches, extras = [], []
    half = min(int(select) // 2, hard.shape[1])
    for s in order:
        if not cur.fits(s):
            continue
        cur.add(s)
        row = hard[s]
        far = row[half:]
        take = min(int(select) - half, len(far))
        picks = list(row[:half]) + (list(rng.choice(far, size=take, replace=False)) if take else [])
        for t in picks:
            if len(cur.queries) >= batch_size:
                break
            j = next((j for j in by_tile.get(int(t), ()) if cur.fits(j)), None)
            if j is not None:
                cur.add(j)
            elif len(cur.extras) < extra and cur.fits_extra(t):
                cur.add_extra(t)
        if len(cur.queries) >= batch_size:
            batches.append(cur.queries)
            extras.append(cur.extras)
            cur.reset()
    batches += _rest(order, batch_size, cur, used, extras)
    return batches, extras
