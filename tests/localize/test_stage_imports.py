"""The localize stage does not climb into the learned subsystem: it asks the estimator's class
how many pairs a call takes (:meth:`slicecli.estimators.base.Estimator.pairs_per_call`) instead
of resolving a torch device itself (issue 33: ``_auto_batch`` imported
``slicecli.learned.runtime.resolve_device``, tying localize to the learned room)."""

from test_architecture import PACKAGE, climbing, imports, modules


def test_no_localize_module_imports_slicecli_learned():
    edges, _ = imports(modules(PACKAGE), "slicecli")
    assert climbing(edges, [("slicecli.localize", "slicecli.learned")]) == []


def test_stage_chunk_sizes_come_from_the_estimator_class():
    from slicecli.estimators import estimator_class
    from slicecli.localize import ImageLocalizeConf
    from slicecli.localize.stage import plan_chunks

    class P:  # a pair as plan_chunks reads it
        def __init__(self, q, r):
            self.query, self.ref_id = type("Q", (), {"query_id": q})(), r

    todo = [P(f"q{i // 2}", f"t{i}") for i in range(5)]
    assert plan_chunks(ImageLocalizeConf(estimator="oracle"), todo) == [[0], [1], [2], [3], [4]]
    assert plan_chunks(ImageLocalizeConf(estimator="oracle", batch=2), todo) == [[0, 1], [2, 3], [4]]
    assert estimator_class("slice-loc").pairs_per_call({"device": "cuda"}) == 8
    assert estimator_class("slice-loc").pairs_per_call({"device": "cpu"}) == 1
    assert estimator_class("oracle").pairs_per_call({}) == 1


def test_query_chunks_hold_three_deep_queries_and_stay_small_for_shallow_ones():
    """bev groups by query: a chunk holds whole queries that share tiles, up to 32 pairs or three
    of the deepest queries. Nine top-20 queries, each trio sharing a tile -> three chunks of three
    (with one query a chunk, a top-20 query decodes every one of its tiles again, sharing none with
    the queries that retrieved them too); twelve top-5 queries sharing one tile -> two chunks of six
    (30 pairs each: larger chunks would balance worse on the workers)."""
    from slicecli.localize import ImageLocalizeConf
    from slicecli.localize.stage import plan_chunks

    class P:
        def __init__(self, q, r):
            self.query, self.ref_id = type("Q", (), {"query_id": q})(), r

    # query q's last candidate is its trio's shared tile, the others its own
    deep = [P(f"q{i // 20}", f"s{i // 60}" if i % 20 == 19 else f"t{i}") for i in range(9 * 20)]
    chunks = plan_chunks(ImageLocalizeConf(estimator="bev"), deep)
    assert [len(c) for c in chunks] == [60, 60, 60]
    assert sorted(i for c in chunks for i in c) == list(range(180))
    shallow = [P(f"q{i // 5}", "s" if i % 5 == 4 else f"t{i}") for i in range(12 * 5)]
    assert [len(c) for c in plan_chunks(ImageLocalizeConf(estimator="bev"), shallow)] == [30, 30]
