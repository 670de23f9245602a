import math

import pandas as pd

from slicecli.rerank import select


def table():
    return pd.DataFrame({
        "query_id": ["b", "b", "b", "a", "a", "c", "c"],
        "ref_id": ["t1", "t2", "t3", "u1", "u2", "v1", "v2"],
        "rank": [1, 2, 3, 1, 2, 1, 2],
        "lg_nfa": [0.5, -3.0, -3.0, math.inf, math.inf, -1.0, -0.5],
    })


def test_rerank_picks_lowest_nfa_ties_by_rank_and_keeps_query_order():
    got = select(table())
    assert got["query_id"].tolist() == ["b", "a", "c"]
    # b: -3.0 twice -> the better rank (t2); a: all inf -> rank 1; c: -1.0
    assert got["ref_id"].tolist() == ["t2", "u1", "v1"]


def test_no_rerank_and_topk():
    assert select(table(), rerank=False)["ref_id"].tolist() == ["t1", "u1", "v1"]
    assert select(table(), topk=1)["ref_id"].tolist() == ["t1", "u1", "v1"]
    assert select(table(), topk=2)["ref_id"].tolist() == ["t2", "u1", "v1"]
