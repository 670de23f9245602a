"""The retrieval encoder's training batches (slicecli.retrieval.batches): no false negative in a
batch, GPS batches of neighbours, DSS batches of the model's hardest tiles, exact mining."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slicecli.retrieval import batches


def _world(n, tiles, seed):
    """n queries on a line, positive tile = nearest tile of ``tiles`` on the line; the two
    neighbouring tiles are semi-positives (as VIGOR's overlapping tiles)."""
    rng = np.random.default_rng(seed)
    x = np.sort(rng.uniform(0, tiles, n))
    pos = np.minimum(x.astype(np.int64), tiles - 1)
    semi = np.stack([pos - 1, pos + 1, np.full(n, -1)], axis=1)
    semi[(semi < 0) | (semi >= tiles)] = -1
    return x, pos, semi


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 60), st.integers(2, 9), st.integers(0, 2**32 - 1))
def test_gps_batches_with_semi_hold_no_false_negative(n, B, seed):
    x, pos, semi = _world(n, max(3, n // 2), seed)
    xy = np.stack([x * 10.0, np.zeros(n)], axis=1)
    b = batches.make_batches(n, B, np.random.default_rng(seed), positives=pos, xy=xy, neighbours=B, semi=semi)
    flat = [i for bb in b for i in bb]
    # every query at most once, each batch of 2..B
    assert len(flat) == len(set(flat)) and all(2 <= len(bb) <= B for bb in b)
    # a query's positive is never another member's positive or semi-positive: no false negative
    for bb in b:
        tiles = [int(pos[i]) for i in bb]
        assert len(set(tiles)) == len(tiles)
        for i in bb:
            others = set(tiles) - {int(pos[i])}
            assert not others & {int(t) for t in semi[i] if t >= 0}, (bb, i)


def test_gps_batches_without_semi_are_unchanged_by_the_rule_object():
    # the shipped polar-tiny's batches (semi=None): the rule reduces to "no shared positive";
    # a reimplementation of the original loop gives exactly the same batches
    rng = np.random.default_rng(3)
    n, B = 97, 8
    xy = rng.uniform(0, 500, (n, 2))
    pos = rng.integers(0, 60, n)
    near = batches.gps_neighbours(xy, 16)
    got = batches.make_batches(n, B, np.random.default_rng(5), positives=pos, near=near)

    order = [int(i) for i in np.random.default_rng(5).permutation(n)]
    used = np.zeros(n, bool)
    want, cur, cur_pos = [], [], set()

    def add(i):
        if used[i] or pos[i] in cur_pos:
            return False
        used[i] = True
        cur.append(i)
        cur_pos.add(pos[i])
        return True

    for s in order:
        if used[s] or not add(s):
            continue
        for j in near[s]:
            if len(cur) >= B:
                break
            add(int(j))
        if len(cur) >= B:
            want.append(cur)
            cur, cur_pos = [], set()
    for i in [i for i in order if not used[i]]:
        if len(cur) >= B or pos[i] in cur_pos:
            if len(cur) >= 2:
                want.append(cur)
            cur, cur_pos = [], set()
        add(i)
    if len(cur) >= 2:
        want.append(cur)
    assert got == want


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 30), st.integers(4, 25), st.integers(0, 12), st.integers(1, 7), st.integers(0, 2**32 - 1))
def test_hard_tiles_equal_a_stable_sort_without_positive_and_semi(n, M, k, block, seed):
    rng = np.random.default_rng(seed)
    # coarse values: equal similarities (ties) are common
    q = rng.integers(-2, 3, (n, 3)).astype(np.float32)
    t = rng.integers(-2, 3, (M, 3)).astype(np.float32)
    pos = rng.integers(0, M, n)
    semi = rng.integers(-1, M, (n, 3))
    got = batches.hard_tiles(q, t, pos, semi, k, block=block)
    kk = min(k, M - 4)
    assert got.shape == (n, max(kk, 0)) and got.dtype == np.int64
    for i in range(n):
        s = (q[i] @ t.T).astype(np.float64)
        banned = {int(pos[i])} | {int(v) for v in semi[i] if v >= 0}
        ranked = [j for j in np.lexsort((np.arange(M), -s)) if j not in banned]
        assert list(got[i]) == ranked[:kk]
        # a mined tile is never the positive nor a semi-positive
        assert not set(got[i].tolist()) & banned


def test_dss_batches_hold_the_seeds_hardest_tiles_and_no_false_negative():
    # 8 queries, query i's positive tile i; tiles 8..11 are nobody's positive.
    # query 0 is mined to tiles [3, 9, 5, 10]; select 2 takes the nearest one (3) and one drawn
    # from the rest of the row; every row is mined likewise.
    n = 8
    pos = np.arange(n)
    semi = np.full((n, 3), -1)
    semi[0, 0] = 5  # tile 5 holds query 0's camera too: query 5 may never share query 0's batch
    hard = np.array([[3, 9, 5, 10]] + [[(i + 1) % n, 8 + i % 4, (i + 2) % n, 8 + (i + 1) % 4] for i in range(1, n)])
    semi_rows = semi.copy()
    for seed in range(20):
        b, ex = batches.dss_batches(n, 4, np.random.default_rng(seed), positives=pos, hard=hard, select=2,
                                    semi=semi_rows, extra=1)
        assert len(b) == len(ex)
        flat = [i for bb in b for i in bb]
        assert len(flat) == len(set(flat))
        seen = set()
        for bb, e in zip(b, ex):
            assert 2 <= len(bb) <= 4 and len(e) <= 1
            members = {int(pos[i]) for i in bb}
            claimed = members | {int(t) for i in bb for t in semi_rows[i] if t >= 0}
            assert not set(e) & claimed  # an extra negative is no member's positive or semi-positive
            assert not (0 in bb and 5 in bb)
            if bb[0] == 0 and 3 not in seen:  # query 0 seeded this batch: its nearest mined tile's query joined
                assert bb[1] == 3
            seen |= set(bb)
    # with extras allowed, some batch uses a tile that has no query (8..11)
    b, ex = batches.dss_batches(n, 4, np.random.default_rng(0), positives=pos, hard=hard, select=4, semi=semi,
                                extra=2)
    assert any(t >= 8 for e in ex for t in e)
    # extra=0: Sample4Geo's pairs only
    _, ex0 = batches.dss_batches(n, 4, np.random.default_rng(0), positives=pos, hard=hard, select=4, semi=semi)
    assert all(e == [] for e in ex0)


def test_hard_tiles_refuses_nothing_and_k_zero_is_empty():
    got = batches.hard_tiles(np.eye(2, dtype=np.float32), np.eye(2, dtype=np.float32), np.array([0, 1]), None, 0)
    assert got.shape == (2, 0)


@pytest.mark.parametrize("n", [2, 32])
def test_dss_uses_every_query_once_when_nothing_conflicts(n):
    pos = np.arange(n)
    hard = np.stack([(np.arange(n) + d) % n for d in range(1, min(n, 6))], axis=1)
    b, _ = batches.dss_batches(n, 8, np.random.default_rng(1), positives=pos, hard=hard, select=4)
    assert sorted(i for bb in b for i in bb) == list(range(n))
