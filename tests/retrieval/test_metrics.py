import numpy as np
import pytest

from slicecli.retrieval.metrics import metrics_from_scores, one_percent_k, positive_ranks, recall_metrics


def _emb_from_scores(scores):
    """Embeddings whose inner products are exactly ``scores`` (N, M): q = rows, t = identity."""
    s = np.asarray(scores, np.float32)
    return s, np.eye(s.shape[1], dtype=np.float32)


def test_closed_form_recalls_and_hit_rate():
    # 4 queries x 6 tiles; positive and semi-positives hand-placed
    s = np.array([
        [0.9, 0.1, 0.2, 0.3, 0.0, 0.0],  # positive 0 first: rank 0
        [0.5, 0.9, 0.8, 0.1, 0.0, 0.0],  # positive 2, tile 1 above (a semi): rank 1, hit
        [0.5, 0.6, 0.7, 0.8, 0.9, 0.1],  # positive 0, 4 above (1,2 semis): rank 4, no hit
        [0.3, 0.3, 0.3, 0.3, 0.3, 0.3],  # all tied: strictly greater counts -> rank 0
    ])
    pos = np.array([0, 2, 0, 5])
    semi = np.array([[1, 2, 3], [1, -1, -1], [1, 2, -1], [0, 1, 2]])
    q, t = _emb_from_scores(s)
    rank, hit = positive_ranks(q, t, pos, semi, chunk=3)
    assert rank.tolist() == [0, 1, 4, 0]
    assert hit.tolist() == [0, 0, 2, 0]
    m = recall_metrics(rank, hit, 6)
    assert m["R@1"] == pytest.approx(50.0)
    assert m["R@5"] == pytest.approx(100.0)
    assert m["hit_rate"] == pytest.approx(75.0)
    assert m["R@1%_k"] == 1 and m["R@1%"] == pytest.approx(50.0)
    ref = metrics_from_scores(s, pos, semi)
    assert {k: ref[k] for k in m} == m


def test_ties_with_the_positive_do_not_count():
    s = np.array([[0.5, 0.5, 0.5, 0.4]], np.float32)
    rank, hit = positive_ranks(*_emb_from_scores(s), [1])
    assert rank[0] == 0 and hit[0] == 0
    s = np.array([[0.5, 0.5000001, 0.5, 0.4]], np.float32)
    rank, _ = positive_ranks(*_emb_from_scores(s), [0])
    assert rank[0] == 1


def test_one_percent_k():
    assert one_percent_k(50) == 1 and one_percent_k(199) == 1 and one_percent_k(200) == 2
    assert one_percent_k(90618) == 906


def test_semi_positive_duplicates_and_positive_listed_as_semi():
    s = np.array([[0.1, 0.9, 0.8, 0.7]], np.float32)
    rank, hit = positive_ranks(*_emb_from_scores(s), [0], [[1, 1, 0]])
    assert rank[0] == 3 and hit[0] == 2  # tile 1 masked once; the positive never masks itself


@pytest.mark.parametrize("chunk", [1, 7, 1000])
def test_chunked_equals_unchunked(rng, chunk):
    n, m, d = 53, 211, 16
    q = rng.normal(size=(n, d)).astype(np.float32)
    t = rng.normal(size=(m, d)).astype(np.float32)
    t[5] = t[6]  # exact tie between two tiles
    pos = rng.integers(0, m, n)
    semi = rng.integers(-1, m, (n, 3))
    r1, h1 = positive_ranks(q, t, pos, semi, chunk=chunk)
    r0, h0 = positive_ranks(q, t, pos, semi, chunk=n)
    assert (r1 == r0).all() and (h1 == h0).all()
    ref = metrics_from_scores(q.astype(np.float64) @ t.T.astype(np.float64), pos, semi)
    got = recall_metrics(r1, h1, m)
    # float32 vs float64 products may differ only on near-ties; allow none here (random data)
    assert got["R@10"] == pytest.approx(ref["R@10"]) and got["hit_rate"] == pytest.approx(ref["hit_rate"])


def test_candidates_restrict_ranks():
    s = np.array([[0.1, 0.9, 0.8, 0.7], [0.9, 0.1, 0.2, 0.3]], np.float32)
    mask = np.array([[True, False, True, False], [False, True, True, True]])
    rank, hit = positive_ranks(*_emb_from_scores(s), [0, 0], candidates=lambda rows: mask[rows])
    assert rank.tolist() == [1, 4]  # only tile 2 counts; the second positive is outside: a miss (rank = M)
