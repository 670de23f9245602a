"""calibrate: the least-squares fit recovers known piecewise densities; the CLI on hand-made runs."""
import json

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from _helpers import run_cli

from slicecli.calibrate import fit, ks_distance, sample
from slicecli.errors import SlicecliError
from slicecli.nullmodel import BackgroundModel


def _flat(m):
    return m.y1 / m.int0


@pytest.mark.parametrize("truth", [BackgroundModel.default(), BackgroundModel(30.0, 1.0, 100.0, 0.2),
                                   BackgroundModel(80.0, 2.0, 150.0, 0.5)])  # x0 = 173.3
def test_fit_recovers_known_constants(truth):
    t = sample(truth, 100_000, np.random.default_rng(1))
    f = fit(t)
    assert f.model.x1 == pytest.approx(truth.x1, abs=2.5)
    assert f.model.x0 == pytest.approx(truth.x0, abs=2.5)
    assert _flat(f.model) == pytest.approx(_flat(truth), rel=0.03)
    assert f.ks < 0.01
    assert ks_distance(t, truth) < 0.01


def test_sampler_matches_cdf():
    m = BackgroundModel.default()
    t = sample(m, 50_000, np.random.default_rng(2))
    assert t.min() >= 0 and t.max() <= m.x0
    for q in (10.0, m.x1, 90.0, 120.0):
        assert np.mean(t <= q) == pytest.approx(float(m.cdf(q)), abs=0.01)


def test_too_few_thetas():
    with pytest.raises(SlicecliError, match="only 5"):
        fit(np.arange(5.0))


def _run(tmp_path, truth, n_wrong=800, n_pos=200, n=12, positive_col=True):
    """LOC.csv + LOC.slices.csv: wrong pairs with 2 zeros (camera-defining) + n-2 null draws,
    positive pairs with small errors."""
    rng = np.random.default_rng(0)
    loc = ["query_id,ref_id,lg_nfa" + (",positive" if positive_col else "")]
    sl = ["query_id,ref_id,slice,theta,inlier,accepted"]
    for i in range(n_wrong + n_pos):
        wrong = i < n_wrong
        th = np.concatenate([[0.0, 0.0], sample(truth, n - 2, rng) if wrong else rng.uniform(0, 3, n - 2)])
        loc.append(f"q{i},t{i},1.0" + ((",false" if wrong else ",true") if positive_col else ""))
        sl += [f"q{i},t{i},{k},{v:.6f},false,false" for k, v in enumerate(th)]
    (tmp_path / "LOC.csv").write_text("\n".join(loc) + "\n")
    (tmp_path / "LOC.slices.csv").write_text("\n".join(sl) + "\n")
    return tmp_path / "LOC.csv"


def test_cli_fits_wrong_reference_thetas(tmp_path, capsys):
    """The CLI fits exactly the wrong-reference pairs' errors without each pair's two
    camera-defining zeros (the same model as fit() on those thetas, bit for bit), which
    recover the truth within the fit's spread at 8,000 samples; --all fits every pair's."""
    import pandas as pd

    truth = BackgroundModel(40.0, 1.0, 120.0, 0.1)
    loc = _run(tmp_path, truth)
    out = tmp_path / "null.json"
    code, o, e = run_cli(capsys, "calibrate", "--loc", loc, "--out", out)
    assert code == 0, e
    m = BackgroundModel.load(out)
    sl = pd.read_csv(tmp_path / "LOC.slices.csv")
    wrong = sl[sl.query_id.str[1:].astype(int) < 800]
    t_wrong = wrong[wrong.theta > 0].theta.to_numpy()
    assert len(t_wrong) == 8000
    ref = fit(t_wrong).model
    assert (m.x1, m.y1, m.x2, m.y2) == (ref.x1, ref.y1, ref.x2, ref.y2)
    # 2.5 deg at 100,000 samples (test_fit_recovers_known_constants) scales as 1/sqrt(n)
    tol = 2.5 * (100_000 / 8000) ** 0.5
    assert m.x1 == pytest.approx(truth.x1, abs=tol) and m.x0 == pytest.approx(truth.x0, abs=tol)
    assert "SPEC 4 (reference)" in o and "KS" in o and "8000 slice errors" in o
    assert json.loads(out.read_text())["name"].startswith("calibrated")
    # --all adds the positives' small errors (uniform on [0, 3] deg): another fit, that of all
    # 10,000 thetas, with a flat part that starts higher
    code, o, e = run_cli(capsys, "calibrate", "--loc", loc, "--out", tmp_path / "all.json", "--all")
    assert code == 0, e
    assert "10000 slice errors" in o
    m_all = BackgroundModel.load(tmp_path / "all.json")
    # per pair, all but its two smallest errors, in file order
    keep = sl.groupby("query_id", sort=False).theta.rank(method="first") > 2
    ref_all = fit(sl.theta[keep].to_numpy()).model
    assert (m_all.x1, m_all.y1, m_all.x2, m_all.y2) == (ref_all.x1, ref_all.y1, ref_all.x2, ref_all.y2)
    assert (m_all.x1, m_all.y1) != (m.x1, m.y1)


def test_cli_errors(tmp_path, capsys):
    loc = _run(tmp_path, BackgroundModel.default(), n_wrong=0, n_pos=30)
    code, _, e = run_cli(capsys, "calibrate", "--loc", loc, "--out", tmp_path / "n.json")
    assert code == 2 and "no pair with a wrong reference" in e and len(e.strip().splitlines()) == 1
    loc = _run(tmp_path, BackgroundModel.default(), n_wrong=30, n_pos=0, positive_col=False)
    code, _, e = run_cli(capsys, "calibrate", "--loc", loc, "--out", tmp_path / "n.json")
    assert code == 2 and "--all" in e
    (tmp_path / "LOC.slices.csv").write_text("")
    code, _, e = run_cli(capsys, "calibrate", "--loc", loc, "--out", tmp_path / "n.json", "--all")
    assert code == 2 and "empty" in e and "LOC.slices.csv" in e
    assert not (tmp_path / "n.json").exists()


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 4), st.one_of(st.sampled_from([0.0, 1.5, 3.0, float("nan")]),
                                                       st.floats(0, 180))), min_size=0, max_size=40))
def test_drop_two_smallest_equals_the_pandas_rank_definition(rows):
    """The sort-based drop equals pandas' groupby rank(method="first") > 2, ties and NaN included."""
    import pandas as pd

    from slicecli.calibrate import drop_defining_pair

    df = pd.DataFrame(rows or [], columns=["query_id", "theta"]).astype({"theta": float})
    df["ref_id"] = "t"
    r = df.groupby(["query_id", "ref_id"], sort=False)["theta"].rank(method="first")
    want = df["theta"].to_numpy(float)[(r > 2).to_numpy()]
    got = drop_defining_pair(df)
    assert np.array_equal(got, want)
