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
