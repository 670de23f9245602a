"""Numbers leave the program lossless: every float written reads back bit-identical."""

import csv
import math
from pathlib import Path

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from _helpers import run_cli
from slicecli.formats import float_text, read_slice_poses

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "vigor_synth"


@given(st.floats(allow_nan=False, width=64) | st.floats(allow_nan=False, width=32))
def test_float_text_round_trips(v):
    assert float(float_text(v)) == v
    assert float(float_text(np.float64(v))) == v
    f32 = np.float32(v) if abs(v) < 3e38 else np.float32(0.0)
    assert np.float32(float(float_text(f32))) == f32  # a float32 reads back as that float32


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_localize_outputs_equal_the_values_in_memory(tmp_path, capsys):
    """Poses with 17 significant digits: the slice-pose CSV import, OSA-CVL and LOC.csv keep
    every bit (the old 6 decimals moved lg NFA by up to 7e-6 on the public poses)."""
    from slicecli import osa
    from slicecli.formats import write_slice_poses
    from slicecli.nullmodel import BackgroundModel

    rng = np.random.default_rng(0)
    cam = np.array([301.123456789012, 287.98765432109876])
    recs = []
    for q in range(20):
        psi = rng.uniform(0, 360)
        az = np.radians(psi + 30.0 * np.arange(12))
        d = rng.uniform(30, 120, 12)
        xy = cam + d[:, None] * np.stack([np.sin(az), -np.cos(az)], 1) + rng.normal(0, 3, (12, 2))
        hd = (psi + rng.normal(0, 2, 12)) % 360.0
        recs.append((f"q{q}", "", xy, hd, None))
    poses = write_slice_poses(tmp_path / "poses.csv", recs)
    back = {q.query_id: q for q in read_slice_poses(poses).queries}
    for qid, _, xy, hd, _ in recs:
        assert np.array_equal(back[qid].xy, xy) and np.array_equal(back[qid].heading, hd)
    out = tmp_path / "LOC.csv"
    assert run_cli(capsys, "localize", "--slice-poses", poses, "--out", out)[0] == 0
    res = osa.estimate(np.stack([r[2] for r in recs]), np.stack([r[3] for r in recs]), null=BackgroundModel.default())
    rows = {r["query_id"]: r for r in _rows(out)}
    for k, (qid, *_rest) in enumerate(recs):
        r = rows[qid]
        assert float(r["x"]) == res.xy[k, 0] and float(r["y"]) == res.xy[k, 1]
        assert float(r["heading"]) == res.heading[k]
        assert float(r["lg_nfa"]) == res.lg_nfa[k] or (math.isinf(res.lg_nfa[k]) and r["lg_nfa"] == "inf")
    theta = {(r["query_id"], int(r["slice"])): float(r["theta"]) for r in _rows(tmp_path / "LOC.slices.csv")}
    for k, (qid, *_rest) in enumerate(recs):
        assert all(theta[qid, i] == res.theta[k, i] for i in range(12))


def test_image_localize_journal_and_outputs_keep_the_estimators_values(tmp_path, capsys):
    """The csv estimator hands localize full-precision poses: the journal and LOC.poses.csv
    give them back bit-identical, with the truth columns computed from them."""
    from slicecli.datasets.vigor import read_split
    from slicecli.formats import write_slice_poses

    sp = read_split(SAMPLE, "SynthB", "same_area_test")
    rng = np.random.default_rng(1)
    recs = [(q.query_id, q.positive.name, rng.uniform(0, 256, (12, 2)) + 1 / 3, rng.uniform(0, 360, 12) + 1 / 7,
             rng.uniform(0, 1, 12)) for q in sp.queries[:3]]
    poses = write_slice_poses(tmp_path / "in.csv", recs)
    out = tmp_path / "LOC.csv"
    code, _, err = run_cli(capsys, "localize", "--root", SAMPLE, "--city", "SynthB", "--estimator", "csv",
                           "--estimator-set", f"path={poses}", "--limit", 3, "--no-progress", "--out", out)
    assert code == 0, err
    got = {}
    for r in _rows(tmp_path / "LOC.poses.csv"):
        got[r["query_id"], int(r["slice"])] = (float(r["x"]), float(r["y"]), float(r["heading"]), float(r["score"]))
    for qid, _, xy, hd, sc in recs:
        for i in range(12):
            assert got[qid, i] == (xy[i, 0], xy[i, 1], hd[i], sc[i])
