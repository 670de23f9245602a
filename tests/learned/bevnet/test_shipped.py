"""The shipped bev-net weights reproduce their model card's REFERENCE lines on the CPU."""
import csv
import re
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from _helpers import run_cli  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
MODELS = REPO / "sample_data" / "models"
WEIGHTS, CARD, NULL = MODELS / "bev_net.pt", MODELS / "bev_net.md", MODELS / "bev_net.null.json"
ROOT = REPO / "sample_data" / "vigor_synth"
LINE = re.compile(r"REFERENCE: city (\w+), split (\w+), first (\d+) panoramas, rotation noise (\d+), seed (\d+): "
                  r"median slice scene-position error ([0-9.]+) m, ([0-9.]+) % < 3 m, "
                  r"median slice heading error ([0-9.]+) deg")
NO_MATCH_LINE = re.compile(r"REFERENCE no-match: (\d+) of (\d+) slices")


def test_shipped_bev_net_reproduces_its_model_card(capsys, tmp_path):
    """``localize --estimator bev-net`` on the committed sample with the shipped weights and their
    background model gives the card's numbers. Tolerances (the card's "Reference subset"): the
    float32 convolutions and FFTs of another x86-64 CPU differ by ~1e-6 relative; the outputs are
    continuous in the scores (sub-cell parabola: < 1e-3 m per 1e-6) except where two cells or
    headings tie to 1e-6, so: the median slice error within 0.05 m, the share < 3 m within one
    slice of 24, the median heading within 0.5 deg (a heading step halving is 3.75 deg), and the
    no-match count exact (p moves by at most 0.25 x scale x the score error, ~7e-6; the card's
    nearest p is 0.0006 from the threshold, 80 times more)."""
    assert WEIGHTS.exists() and CARD.exists() and NULL.exists()
    assert WEIGHTS.stat().st_size < 500e3, "the shipped weights are meant to be small"
    text = CARD.read_text()
    m = LINE.search(text)
    assert m, "model card lacks its REFERENCE line"
    city, split, limit, noise, seed = m.group(1), m.group(2), m.group(3), m.group(4), m.group(5)
    med, share, ori = float(m.group(6)), float(m.group(7)), float(m.group(8))
    out = tmp_path / "loc.csv"
    code, _, err = run_cli(capsys, "localize", "--root", ROOT, "--city", city, "--split", split, "--estimator", "bev-net",
                           "--estimator-set", f"weights={WEIGHTS}", "--limit", limit, "--rotation-noise", noise,
                           "--seed", seed, "--no-single-shot", "--no-progress", "--null", NULL, "--out", out)
    assert code == 0, err
    poses = list(csv.DictReader(open(tmp_path / "loc.poses.csv")))
    gt = {r["query_id"]: float(r["gt_heading"]) for r in csv.DictReader(open(out))}
    e = np.array([float(r["slice_err_m"]) for r in poses])
    d = np.array([abs((float(r["heading"]) - gt[r["query_id"]] + 180) % 360 - 180) for r in poses])
    assert abs(np.median(e) - med) < 0.05, f"median slice error {np.median(e):.3f} m, card {med}"
    assert abs(100 * np.mean(e < 3) - share) <= 100 * 1 / e.size + 0.05, "share < 3 m off by more than one slice"
    assert abs(np.median(d) - ori) < 0.5, f"median heading error {np.median(d):.2f}, card {ori}"
    k = NO_MATCH_LINE.search(text)
    assert k, "card lacks its no-match REFERENCE line"
    score = np.array([float(r["score"]) for r in poses])  # 1 - p(no match)
    assert score.size == int(k.group(2))
    assert int((score <= 0.5).sum()) == int(k.group(1)), "no-match slices differ from the card"
