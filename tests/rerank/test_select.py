import math

import pandas as pd
import pytest

from slicecli.rerank import select


def table():
    return pd.DataFrame({
        "query_id": ["b", "b", "b", "a", "a", "c", "c", "d", "d"],
        "ref_id": ["t1", "t2", "t3", "u1", "u2", "v1", "v2", "w1", "w2"],
        "rank": [1, 2, 3, 1, 2, 1, 2, 1, 2],
        "lg_nfa": [0.5, -3.0, -3.0, math.inf, math.inf, -1.0, -0.5, 2.0, 0.3],
    })


def test_meaningful_rerank_picks_lowest_nfa_ties_by_rank_and_keeps_query_order():
    got = select(table())
    assert got["query_id"].tolist() == ["b", "a", "c", "d"]
    # b: -3.0 twice -> the better rank (t2); a: all inf -> rank 1; c: -1.0;
    # d: nothing meaningful (2.0, 0.3) -> the retrieval's rank 1, not the lower 0.3
    assert got["ref_id"].tolist() == ["t2", "u1", "v1", "w1"]


def test_min_mode_tau_no_rerank_and_topk():
    assert select(table(), mode="min")["ref_id"].tolist() == ["t2", "u1", "v1", "w2"]
    assert select(table(), tau=-2.0)["ref_id"].tolist() == ["t2", "u1", "v1", "w1"]
    assert select(table(), tau=-0.75)["ref_id"].tolist() == ["t2", "u1", "v1", "w1"]
    assert select(table(), rerank=False)["ref_id"].tolist() == ["t1", "u1", "v1", "w1"]
    assert select(table(), topk=1)["ref_id"].tolist() == ["t1", "u1", "v1", "w1"]
    assert select(table(), topk=2)["ref_id"].tolist() == ["t2", "u1", "v1", "w1"]
    with pytest.raises(ValueError):
        select(table(), mode="max")
