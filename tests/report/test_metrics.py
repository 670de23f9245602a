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
