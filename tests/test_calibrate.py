"""calibrate: the least-squares fit recovers known piecewise densities; the CLI on hand-made runs."""
import json

import numpy as np
import pytest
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
    truth = BackgroundModel(40.0, 1.0, 120.0, 0.1)
    loc = _run(tmp_path, truth)
    out = tmp_path / "null.json"
    code, o, e = run_cli(capsys, "calibrate", "--loc", loc, "--out", out)
    assert code == 0, e
    m = BackgroundModel.load(out)
    assert m.x1 == pytest.approx(truth.x1, abs=6)
    assert m.x0 == pytest.approx(truth.x0, abs=6)
    assert "SPEC 4 (reference)" in o and "KS" in o and "8000 slice errors" in o
    assert json.loads(out.read_text())["name"].startswith("calibrated")
    # --all adds the positives' small errors: a different (worse-looking) fit
    code, o, e = run_cli(capsys, "calibrate", "--loc", loc, "--out", tmp_path / "all.json", "--all")
    assert code == 0, e
    assert "10000 slice errors" in o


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
