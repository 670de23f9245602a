import json

import numpy as np
import pytest

from slicecli.errors import SlicecliError
from slicecli.nullmodel import BackgroundModel

X1, Y1, X2, Y2 = 49.82, 5.48496e-3, 126.474, 3.59354e-4


def test_derived_constants_match_spec():
    m = BackgroundModel.default()
    k = (Y1 - Y2) / (X1 - X2)
    b = Y1 - k * X1
    assert m.k == pytest.approx(-6.6868e-5, rel=1e-4) and m.k == pytest.approx(k, rel=1e-15)
    assert m.b == pytest.approx(8.8163e-3, rel=1e-4) and m.b == pytest.approx(b, rel=1e-12)
    assert m.x0 == pytest.approx(131.848, abs=1e-3)
    assert m.int0 == pytest.approx(0.498221, abs=1e-6)


def test_q_values_at_key_points():
    m = BackgroundModel.default()
    int0 = X1 * Y1 + (m.x0 - X1) * Y1 / 2
    assert m.cdf(0.0) == 0.0
    assert m.cdf(X1) == pytest.approx(X1 * Y1 / int0, rel=1e-14)  # 0.548473...
    assert m.cdf(X1) == pytest.approx(0.5484725, abs=1e-6)
    assert m.cdf(m.x0) == 1.0
    assert m.cdf(m.x0 - 1e-9) == pytest.approx(1.0, abs=1e-9)
    assert m.cdf(180.0) == 1.0
    assert m.cdf(-5.0) == 0.0
    # the flat part is linear in theta; hand value at 10 deg
    assert m.cdf(10.0) == pytest.approx(10 * Y1 / int0, rel=1e-14)
    # the linear part: area of the flat block plus a trapezoid
    t = 90.0
    expected = (X1 * Y1 + (Y1 + (m.k * t + m.b)) * (t - X1) / 2) / int0
    assert m.cdf(t) == pytest.approx(expected, rel=1e-14)


def test_q_monotone_continuous_and_density_integrates_to_one():
    m = BackgroundModel.default()
    t = np.linspace(0, 180, 180001)
    q = m.cdf(t)
    assert np.all(np.diff(q) >= 0)
    assert np.all(np.abs(np.diff(q)) < 1e-4)  # no jumps (continuity at x1 and x0)
    assert np.trapezoid(m.pdf(t), t) == pytest.approx(1.0, abs=1e-6)
    # the density is the derivative of Q
    mid = 0.5 * (t[1:] + t[:-1])
    assert np.allclose(np.diff(q) / np.diff(t), m.pdf(mid), atol=1e-7)


def test_save_load_round_trip(tmp_path):
    m = BackgroundModel(40.0, 6e-3, 120.0, 5e-4, name="fit")
    path = m.save(tmp_path / "null.json")
    again = BackgroundModel.load(path)
    assert again == m
    assert again.cdf(75.0) == m.cdf(75.0)


@pytest.mark.parametrize("content, fragment", [
    ("{not json", "not valid JSON"),
    (json.dumps({"x1": 1, "y1": 1, "x2": 2}), "missing key(s) y2"),
    (json.dumps({"x1": 1, "y1": 1, "x2": 2, "y2": 0.5, "xx": 1}), "unknown key(s) xx"),
    (json.dumps({"x1": "a", "y1": 1, "x2": 2, "y2": 0.5}), "x1 must be a number"),
    (json.dumps({"x1": 5, "y1": 1, "x2": 2, "y2": 0.5}), "0 < x1 < x2"),
    (json.dumps({"x1": 1, "y1": 0.1, "x2": 2, "y2": 0.5}), "y1 > y2"),
])
def test_load_errors_name_the_file(tmp_path, content, fragment):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(SlicecliError) as exc:
        BackgroundModel.load(path)
    assert str(path) in str(exc.value) and fragment in str(exc.value)
    assert "\n" not in str(exc.value)


def test_load_missing_file(tmp_path):
    with pytest.raises(SlicecliError, match="not found"):
        BackgroundModel.load(tmp_path / "nope.json")
