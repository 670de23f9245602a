"""report metrics (SPEC 6): the pure functions on small arrays."""
import math

from slicecli.report.metrics import accuracy_row, confusion, most_confident


def test_pure_helpers():
    c = confusion([True, True, False, False, False], [True, False, True, False, False], [1, 2, 3, 4, 5])
    assert (c["TP"], c["FN"], c["FP"], c["TN"]) == (1, 1, 1, 2) and c["avg_m"] == 2.0
    assert math.isnan(confusion([True], [False], [1])["avg_m"])
    assert most_confident([0.2, 0.9, 0.9, 0.1], 2).tolist() == [False, True, True, False]
    assert most_confident([0.5, 0.5, 0.5], 1).tolist() == [True, False, False]  # ties: earlier first
    r = accuracy_row("x", False, [1.0, 2.0], [0.5, 0.5], [True, True])
    assert math.isnan(r["RoTN"]) and r["loc_lt3m"] == 100.0


# Re-ranking metrics over all queries (SPEC 6). Five queries; d has no candidate at all.
# (query, rank, ref, right, loc_err_m): b's rank 2 is a semi-positive (the camera in the tile, not
# the positive) localized 3 m off; e's rank 1 a semi-positive 8 m off.
CANDS = [("a", 1, "A1", True, 1.0), ("a", 2, "A2", False, 300.0),
         ("b", 1, "B1", False, 200.0), ("b", 2, "B2", False, 3.0), ("b", 3, "B3", True, 20.0),
         ("c", 1, "C1", False, 500.0), ("c", 2, "C2", False, 400.0),
         ("e", 1, "E1", False, 8.0), ("e", 2, "E2", True, 0.5)]
QUERIES = ["a", "b", "c", "d", "e"]


def _loc():
    import pandas as pd

    return pd.DataFrame(CANDS, columns=["query_id", "rank", "ref_id", "right", "loc_err_m"])


def test_query_rates_over_all_queries():
    import numpy as np
    import pytest

    from slicecli.report.metrics import query_rates

    # selected: a's positive (0.5 m), b's semi-positive (3 m), c's wrong tile, e's semi-positive (8 m);
    # d has no selection; all accepted except where said
    r = query_rates(["a", "b", "c", "e"], [True, False, False, False], [True, True, True, True],
                    [0.5, 3.0, 500.0, 8.0], QUERIES)
    # SR@1: only a of 5 (not 1 of 4: d counts); the semi-positives count for LS, not SR@1
    assert r == {"SR@1": 20.0, "LS@10m": 60.0, "LS@5m": 40.0, "LS@1m": 20.0}, "denominator must be all 5 queries"
    r = query_rates(["a", "b", "c", "e"], [True, False, False, False], [False, True, True, False],
                    [0.5, 3.0, 500.0, 8.0], QUERIES)
    # a rejected still counts for SR@1 (accepted or not), not for LS; NaN errors never localize
    assert r == {"SR@1": 20.0, "LS@10m": 20.0, "LS@5m": 20.0, "LS@1m": 0.0}, "LS must count accepted selections only"
    assert query_rates(["a"], [True], [True], [np.nan], QUERIES)["LS@10m"] == 0.0
    assert np.isnan(query_rates([], [], [], [], [])["SR@1"]), "0/0 must be NaN"
    with pytest.raises(ValueError, match="'z' is not among"):
        query_rates(["z"], [True], [True], [1.0], QUERIES)
    with pytest.raises(ValueError, match="two selections"):
        query_rates(["a", "a"], [True, True], [True, True], [1.0, 1.0], QUERIES)


def test_oracle_rows_k_limits_and_misses():
    from slicecli.report.metrics import oracle_rows

    loc = _loc()
    # LS@1m: only e's rank 2 (0.5 m; a's 1.0 m is not below 1 m)
    want = {1: (20.0, 40.0, 20.0, 0.0), 2: (40.0, 60.0, 60.0, 20.0), 3: (60.0, 60.0, 60.0, 20.0)}
    for k, (sr, ls10, ls5, ls1) in want.items():
        o, ol = oracle_rows(loc, QUERIES, k)
        # oracle@k: positive among ranks <= k (a; + e's rank 2; + b's rank 3), over 5 queries
        assert o == {"method": f"oracle@{k}", "SR@1": sr}, f"oracle@{k}: rank <= k, denominator 5"
        # oracle-loc@k: some rank <= k within 10 / 5 m, semi-positives included, acceptance ignored
        assert ol == {"method": f"oracle-loc@{k}", "LS@10m": ls10, "LS@5m": ls5, "LS@1m": ls1}, f"oracle-loc@{k}"


def test_precision_curve_thresholds():
    import numpy as np
    import pytest

    from slicecli.report.metrics import precision_curve

    # lg NFA: lower is more confident; the tie at -2 enters together; +inf and NaN never accepted
    s, p = precision_curve([-5, -2, -2, 0.5, np.inf, np.nan], [True, False, True, True, False, True], 8, False)
    assert s.tolist() == [12.5, 37.5, 50.0], "share = accepted / all 8 queries, one point per distinct score"
    assert p == pytest.approx([100.0, 200 / 3, 75.0], rel=1e-15)
    s, p = precision_curve([0.9, 0.2, 0.9], [True, False, False], 4, True)  # posterior: higher first
    assert s.tolist() == [50.0, 75.0] and p == pytest.approx([50.0, 100 / 3], rel=1e-15)
    assert precision_curve([np.inf], [True], 3, False)[0].size == 0


def test_selection_metrics_row_interface():
    import pandas as pd
    import pytest

    from slicecli.report.metrics import selection_metrics

    loc = _loc()
    # a re-ranker's selection: ids only (right and errors come from the candidates), a posterior
    sel = pd.DataFrame({"query_id": ["a", "b", "c", "e"], "ref_id": ["A1", "B2", "C1", "E2"],
                        "posterior": [0.9, 0.8, 0.3, 0.8]})
    acc = sel["posterior"].to_numpy() >= 0.5
    m = selection_metrics(sel, loc, QUERIES, acc, score="posterior")
    assert (m["TP"], m["FP"], m["TN"], m["FN"]) == (2, 1, 1, 0)
    from slicecli.report.metrics import candidate_pairs

    mp = selection_metrics(sel, loc, QUERIES, acc, score="posterior", pairs=candidate_pairs(loc))
    arrays = ("_curve", "_selections")
    assert {k: v for k, v in mp.items() if k not in arrays} == {k: v for k, v in m.items() if k not in arrays}, \
        "the pairs computed once must give the row's own look-up"
    assert all((mp["_selections"][k] == m["_selections"][k]).all() for k in m["_selections"])
    assert m["_selections"]["right"].tolist() == [True, False, False, True]  # the row's selections as looked up
    assert m["avg_m"] == pytest.approx(4.5 / 3, rel=1e-15)
    assert (m["SR@1"], m["LS@10m"], m["LS@5m"]) == (40.0, 60.0, 60.0), "right/err must come from loc's pairs"
    c = m["_curve"]
    assert c["score"] == "posterior" and c["share"].tolist() == [20.0, 60.0, 80.0]
    assert c["precision"] == pytest.approx([100.0, 200 / 3, 50.0], rel=1e-15)
    assert c["point"] == (60.0, m["R@1"])
    with pytest.raises(ValueError, match=r"\(a, A9\) is not among the candidates"):
        selection_metrics(pd.DataFrame({"query_id": ["a"], "ref_id": ["A9"]}), loc, QUERIES, [True])
    with pytest.raises(ValueError, match="higher_is_better"):
        selection_metrics(sel.assign(z=1.0), loc, QUERIES, acc, score="z")
    # err_m overrides the candidates' errors (the Retrieval row's tile-centre distance)
    m2 = selection_metrics(sel, loc, QUERIES, acc, err_m=[0.0, 0.0, 50.0, 0.0])  # c (rejected) is 50 m off
    assert (m2["LS@10m"], m2["avg_m"]) == (60.0, 0.0) and "_curve" not in m2


def test_a_posterior_row_gets_its_calibration_columns():
    """selection_metrics with the posterior as score: ECE and Brier over the row's selections
    against whether each is right (closed form), and the reliability bins for the diagram; an
    lg NFA row gets none (its value is no probability)."""
    import numpy as np
    import pandas as pd
    import pytest

    from slicecli.report.metrics import selection_metrics

    loc = _loc()
    sel = pd.DataFrame({"query_id": ["a", "b", "c", "e"], "ref_id": ["A1", "B3", "C1", "E2"],
                        "posterior": [0.95, 0.75, 0.15, 0.95], "lg_nfa": [-3.0, -1.0, 2.0, -4.0]})
    m = selection_metrics(sel, loc, QUERIES, np.ones(4, bool), score="posterior")
    right = np.array([1, 1, 0, 1])
    p = sel["posterior"].to_numpy()
    assert m["Brier"] == pytest.approx(np.mean((p - right) ** 2), abs=1e-15)
    # bins: [0.1, 0.2) one wrong at 0.15; [0.7, 0.8) one right at 0.75; [0.9, 1] two right at 0.95
    assert m["ECE"] == pytest.approx((0.15 + 0.25 + 2 * 0.05) / 4, abs=1e-12)
    assert [b["n"] for b in m["_reliability"]] == [1, 1, 2]
    from slicecli.rerank.model import ece_chance  # the yardstick beside it: the same selections' chance ECE

    assert (m["ECE_chance"], m["ECE_p"]) == ece_chance(p, right)
    n = selection_metrics(sel, loc, QUERIES, np.ones(4, bool), score="lg_nfa")
    assert "ECE" not in n and "_reliability" not in n
