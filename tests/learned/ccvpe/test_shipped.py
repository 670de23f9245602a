"""The shipped slice nets (tiny, and tiny-match with the no-match bin) reproduce their model cards' reference-subset
numbers on the CPU."""
import csv
import re
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from _helpers import run_cli  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
WEIGHTS = REPO / "sample_data" / "models" / "slice_tiny.pt"
CARD = REPO / "sample_data" / "models" / "slice_tiny.md"
ROOT = REPO / "sample_data" / "vigor_synth"
# the card's machine-checked line (see the model card, "Reference subset")
LINE = re.compile(r"REFERENCE: city (\w+), split (\w+), first (\d+) panoramas, rotation noise (\d+), seed (\d+): "
                  r"median slice scene-position error ([0-9.]+) m, ([0-9.]+) % < 3 m, "
                  r"median slice heading error ([0-9.]+) deg")


MATCH = REPO / "sample_data" / "models" / "slice_match.pt"
MATCH_CARD = REPO / "sample_data" / "models" / "slice_match.md"
MATCH_NULL = REPO / "sample_data" / "models" / "slice_match.null.json"
# the no-match model's second machine-checked line: how many slices its no-match bin took
NO_MATCH_LINE = re.compile(r"REFERENCE no-match: (\d+) of (\d+) slices")


@pytest.mark.parametrize("weights,card", [(WEIGHTS, CARD), (MATCH, MATCH_CARD)], ids=["slice_tiny", "slice_match"])
def test_shipped_weights_reproduce_the_model_card(capsys, tmp_path, weights, card):
    """``localize`` on the committed sample with the shipped weights gives the card's numbers
    (for ``slice_match`` with its refitted background model, and its no-match count)."""
    assert weights.exists() and card.exists()
    assert weights.stat().st_size < 10e6
    m = LINE.search(card.read_text())
    assert m, "model card lacks its REFERENCE line"
    city, split, limit, noise, seed = m.group(1), m.group(2), int(m.group(3)), m.group(4), m.group(5)
    med, share, ori = float(m.group(6)), float(m.group(7)), float(m.group(8))
    out = tmp_path / "loc.csv"
    extra = ["--null", MATCH_NULL] if weights == MATCH else []
    code, _, err = run_cli(capsys, "localize", "--root", ROOT, "--city", city, "--split", split, "--estimator", "ccvpe",
                           "--estimator-set", f"weights={weights}", "--estimator-set", "device=cpu",
                           "--limit", limit, "--rotation-noise", noise, "--seed", seed, "--no-single-shot", "--out", out,
                           *extra)
    assert code == 0, err
    poses = list(csv.DictReader(open(tmp_path / "loc.poses.csv")))
    gt = {r["query_id"]: float(r["gt_heading"]) for r in csv.DictReader(open(out))}
    e = np.array([float(r["slice_err_m"]) for r in poses])
    d = np.array([abs((float(r["heading"]) - gt[r["query_id"]] + 180) % 360 - 180) for r in poses])
    # CPU float differences can move an argmax by a pixel on near-ties: small tolerances
    assert abs(np.median(e) - med) < 0.3
    assert abs(100 * np.mean(e < 3) - share) <= 100 * 2 / e.size
    assert abs(np.median(d) - ori) < 1.0
    if weights == MATCH:
        k = NO_MATCH_LINE.search(card.read_text())
        assert k, "slice_match card lacks its no-match REFERENCE line"
        score = np.array([float(r["score"]) for r in poses])  # 1 - p(no match)
        assert score.size == int(k.group(2))
        # a slice within float noise of p = 0.5 could flip: one slice of tolerance
        assert abs(int((score <= 0.5).sum()) - int(k.group(1))) <= 1


PANO = REPO / "sample_data" / "models" / "pano_tiny.pt"
PANO_CARD = REPO / "sample_data" / "models" / "pano_tiny.md"
PANO_LINE = re.compile(r"REFERENCE: city (\w+), split (\w+), first (\d+) panoramas, rotation noise (\d+), seed (\d+): "
                       r"median single-shot camera error ([0-9.]+) m, median single-shot heading error ([0-9.]+) deg")


def test_shipped_panorama_weights_reproduce_their_model_card(capsys, tmp_path):
    assert PANO.exists() and PANO.stat().st_size < 10e6
    m = PANO_LINE.search(PANO_CARD.read_text())
    assert m, "model card lacks its REFERENCE line"
    city, split, limit, noise, seed = m.group(1), m.group(2), m.group(3), m.group(4), m.group(5)
    med, ori = float(m.group(6)), float(m.group(7))
    out = tmp_path / "loc.csv"
    code, _, err = run_cli(capsys, "localize", "--root", ROOT, "--city", city, "--split", split, "--estimator", "ccvpe",
                           "--estimator-set", f"weights={WEIGHTS}", "--estimator-set", f"single_weights={PANO}",
                           "--estimator-set", "device=cpu", "--limit", limit, "--rotation-noise", noise, "--seed", seed,
                           "--out", out)
    assert code == 0, err
    ss = list(csv.DictReader(open(tmp_path / "loc.single.csv")))
    assert len(ss) == int(limit)
    e = np.array([float(r["loc_err_m"]) for r in ss])
    d = np.array([float(r["ori_err_deg"]) for r in ss])
    # an argmax moving by one output pixel (0.55 m here) on a near-tie is the CPU float tolerance
    assert abs(np.median(e) - med) < 0.6
    assert abs(np.median(d) - ori) < 1.0
