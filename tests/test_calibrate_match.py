"""``calibrate --match`` and the calibrated bev-net on the committed sample: the evidence columns
(raw_x, raw_y, match_logit) are written and read back, the offline re-decision reproduces the
online run exactly, and a calibration file changes exactly the slices its rule says."""
import csv
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

pytest.importorskip("torch")

from _helpers import run_cli  # noqa: E402
from slicecli.calibrate import read_match_evidence  # noqa: E402
from slicecli.estimators.match import IDENTITY, MatchCalibration, nfa_decisions  # noqa: E402
from slicecli.learned.negatives import null_points  # noqa: E402

ROOT = Path(__file__).resolve().parents[1] / "sample_data" / "vigor_synth"


def _localize(capsys, d, name, *sets):
    out = d / f"{name}.csv"
    code, _, err = run_cli(capsys, "localize", "--root", ROOT, "--city", "SynthB", "--split", "same_area_test",
                           "--retrieval", d / "ret.csv", "--topk", "3", "--limit", "9", "--estimator", "bev-net",
                           *sum((["--estimator-set", s] for s in sets), []), "--rotation-noise", "45", "--seed", "0",
                           "--no-single-shot", "--workers", "1", "--no-progress", "--out", out)
    assert code == 0, err
    return out


class _NoCapture:
    """run_cli's capsys for a module fixture, which has none: the output goes to the terminal."""

    def readouterr(self):
        return SimpleNamespace(out="", err="")


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("match")
    code, _, err = run_cli(_NoCapture(), "retrieve", "--root", ROOT, "--city", "SynthB", "--split", "same_area_test",
                           "--weights", "retrieval_polar_tiny", "--topk", "3", "--no-progress", "--out", d / "ret.csv")
    assert code == 0, err
    # the network's own decision (the shipped default brings its calibration)
    return d, _localize(_NoCapture(), d, "loc", "threads=1", "calibration=none")


def _rows(p):
    return list(csv.DictReader(open(p)))


def test_evidence_columns_are_the_pose_before_replacement(run):
    """Kept slices: x, y are raw_x, raw_y; replaced ones (score = 1 - p <= 0.5): the pair's seeded
    uniform points; the score is 1 - sigmoid(-match_logit). Otherwise the columns do not say
    what the estimator knew."""
    _, loc = run
    rows = _rows(loc.with_name("loc.poses.csv"))
    assert len(rows) == 9 * 12
    by_pair = {}
    for r in rows:
        by_pair.setdefault((r["query_id"], r["ref_id"]), []).append(r)
    n_rep = 0
    for (q, f), rs in by_pair.items():
        null = null_points(q, f, 12, 256)
        for k, r in enumerate(rs):
            z, s = float(r["match_logit"]), float(r["score"])
            assert s == pytest.approx(1 / (1 + np.exp(-z)), abs=1e-12)
            xy = [float(r["x"]), float(r["y"])]
            if z <= 0:
                n_rep += 1
                assert xy == null[k].tolist()
                assert [float(r["raw_x"]), float(r["raw_y"])] != xy, "raw: the network's own point, not the draw"
            else:
                assert xy == [float(r["raw_x"]), float(r["raw_y"])]
    assert 0 < n_rep < len(rows), "the sample has slices of both kinds"


def test_offline_identity_redecision_reproduces_the_run_exactly(run):
    _, loc = run
    r = read_match_evidence(loc)
    nx = np.stack([null_points(q, f, 12, r["tile"]) for q, f in zip(r["query_id"], r["ref_id"])])
    lg, acc = nfa_decisions(r["raw_xy"], r["heading"], r["z"], nx, IDENTITY)
    want = {(x["query_id"], x["ref_id"]): float(x["lg_nfa"]) for x in _rows(loc)}
    assert lg.tolist() == [want[k] for k in zip(r["query_id"], r["ref_id"])]


def test_calibrate_match_writes_a_rule_chosen_calibration_that_localize_applies(run, capsys):
    d, loc = run
    out = d / "cal.json"
    code, text, err = run_cli(capsys, "calibrate", "--match", "--loc", loc, "--out", out)
    assert code == 0, err
    assert "<- chosen" in text and "uncalibrated" in text
    cal = MatchCalibration.read(out)
    assert cal.a > 0 and cal.match_threshold in [r["match_threshold"] for r in cal.summary["table"]]
    u = cal.summary["uncalibrated"]
    acc = {(x["query_id"], x["ref_id"]): float(x["lg_nfa"]) < 0 for x in _rows(loc)}
    pos = [x["positive"] == "true" for x in _rows(loc)]
    assert u["positives"] == pytest.approx(100 * np.mean([a for a, p in zip(acc.values(), pos) if p]))
    # a calibration that replaces more than the network would: a shifted logit
    strict = MatchCalibration(a=cal.a, c=cal.c - 1.0, match_threshold=0.5)
    strict.write(d / "strict.json")
    loc2 = _localize(capsys, d, "loc2", "threads=1", f"calibration={d / 'strict.json'}")
    r = read_match_evidence(loc2)
    assert np.array_equal(r["z"], read_match_evidence(loc)["z"]), "the logit is the network's, uncalibrated"
    nx = np.stack([null_points(q, f, 12, r["tile"]) for q, f in zip(r["query_id"], r["ref_id"])])
    lg, _ = nfa_decisions(r["raw_xy"], r["heading"], r["z"], nx, strict)
    want = {(x["query_id"], x["ref_id"]): float(x["lg_nfa"]) for x in _rows(loc2)}
    assert lg.tolist() == [want[k] for k in zip(r["query_id"], r["ref_id"])]
    scores = np.array([float(x["score"]) for x in _rows(loc2.with_name("loc2.poses.csv"))])
    assert np.allclose(np.sort(scores), np.sort(strict.p_match(r["z"]).ravel()), rtol=0, atol=1e-15)


def test_calibrate_match_refuses_a_run_without_evidence(run, capsys, tmp_path):
    _, loc = run
    for f in ("loc.csv", "loc.meta.json"):
        (tmp_path / f).write_text(loc.with_name(f).read_text())
    rows = _rows(loc.with_name("loc.poses.csv"))
    with open(tmp_path / "loc.poses.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=[k for k in rows[0] if k != "match_logit"], extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    code, _, err = run_cli(capsys, "calibrate", "--match", "--loc", tmp_path / "loc.csv", "--out", tmp_path / "c.json")
    assert code != 0 and "match_logit" in err and "loc.poses.csv" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "c.json").exists()
