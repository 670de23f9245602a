"""`slicecli train slice` end to end on the committed sample, and its checkpoint in localize."""
import csv
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from _helpers import run_cli  # noqa: E402
from learned._small import SMALL  # noqa: E402

ROOT = Path(__file__).resolve().parents[3] / "sample_data" / "vigor_synth"
SETS = [a for k, v in SMALL.items() for a in ("--set", f"{k}={list(v) if isinstance(v, tuple) else v}")]


def _train(capsys, out, *extra):
    return run_cli(capsys, "train", "slice", "--root", ROOT, "--city", "SynthA", "--config", "tiny", "--epochs", 1,
                   "--out", out, "--threads", 1, "--no-progress", "--set", "limit=2", "--set", "val_limit=1", *SETS,
                   *extra)


def test_train_one_epoch_then_localize_with_it(capsys, tmp_path):
    w = tmp_path / "w.pt"
    code, out, err = _train(capsys, w)
    assert code == 0, err
    assert "epoch 1/1" in err and "val median slice error" in err and w.exists()
    ck = torch.load(w, weights_only=True)
    assert set(ck) >= {"config", "state_dict", "epoch", "optimizer", "metrics"}
    assert ck["epoch"] == 0 and ck["config"]["train"]["supervision"] == "scene"
    assert ck["config"]["model"]["tile_size"] == 32 and ck["metrics"]["val"]["slices"] == 12
    loc = tmp_path / "loc.csv"
    code, out, err = run_cli(capsys, "localize", "--root", ROOT, "--city", "SynthA", "--estimator", "ccvpe",
                             "--estimator-set", f"weights={w}", "--estimator-set", "threads=1", "--limit", 2,
                             "--out", loc)
    assert code == 0, err
    rows = list(csv.DictReader(open(tmp_path / "loc.poses.csv")))
    assert len(rows) == 24 and all(np.isfinite(float(r["slice_err_m"])) for r in rows)
    assert all(0 <= float(r["score"]) <= 1 for r in rows)
    # resume with a larger total continues at epoch 2, from the saved state: the same weights
    # as two epochs in one run (seeded epochs; the saved optimiser state carries Adam's moments)
    code, out, err = _train(capsys, w, "--resume", "--epochs", 2)
    assert code == 0, err
    assert "epoch 2/2" in err and "epoch 1/2" not in err
    resumed = torch.load(w, weights_only=True)
    assert resumed["epoch"] == 1
    code, out, err = _train(capsys, tmp_path / "two.pt", "--epochs", 2)
    assert code == 0, err
    straight = torch.load(tmp_path / "two.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(resumed["state_dict"][k], v) for k, v in straight.items())
    assert not all(torch.equal(ck["state_dict"][k], v) for k, v in straight.items())  # epoch 2 changed them


def test_same_seed_same_checkpoint_and_camera_supervision(capsys, tmp_path):
    sds = []
    for name in ("a.pt", "b.pt"):
        code, _, err = _train(capsys, tmp_path / name, "--val-split", "none")
        assert code == 0, err
        sds.append(torch.load(tmp_path / name, weights_only=True)["state_dict"])
    assert all(torch.equal(sds[0][k], sds[1][k]) for k in sds[0])
    code, _, err = _train(capsys, tmp_path / "c.pt", "--supervision", "camera", "--val-split", "none", "--device", "auto")
    assert code == 0, err
    ck = torch.load(tmp_path / "c.pt", weights_only=True)
    assert ck["config"]["train"]["supervision"] == "camera"
    assert not all(torch.equal(sds[0][k], ck["state_dict"][k]) for k in sds[0])


def test_bad_settings_are_one_line_errors(capsys, tmp_path):
    code, _, err = _train(capsys, tmp_path / "w.pt", "--set", "learning_rate=1")
    assert code == 2 and "unknown train setting(s) learning_rate" in err
    code, _, err = run_cli(capsys, "train", "slice", "--root", tmp_path, "--city", "Nowhere", "--epochs", 1,
                           "--out", tmp_path / "w.pt")
    assert code == 2 and "no city directory" in err


def test_tiny_pano_trains_on_the_camera_and_gives_the_single_shot_pose(capsys, tmp_path):
    w, wp = tmp_path / "w.pt", tmp_path / "pano.pt"
    code, _, err = _train(capsys, w, "--val-split", "none")
    assert code == 0, err
    code, _, err = run_cli(capsys, "train", "slice", "--root", ROOT, "--city", "SynthA", "--config", "tiny-pano",
                           "--epochs", 1, "--out", wp, "--threads", 1, "--no-progress", "--set", "limit=2",
                           "--set", "val_limit=1", *SETS)
    assert code == 0, err
    assert "val median camera error" in err and "final: median camera error" in err
    ck = torch.load(wp, weights_only=True)
    assert ck["config"]["train"]["supervision"] == "camera" and ck["config"]["model"]["ground"] == "panorama"
    loc = tmp_path / "loc.csv"
    code, _, err = run_cli(capsys, "localize", "--root", ROOT, "--city", "SynthA", "--estimator", "ccvpe",
                           "--estimator-set", f"weights={w}", "--estimator-set", f"single_weights={wp}",
                           "--estimator-set", "threads=1", "--limit", 2, "--out", loc)
    assert code == 0, err
    rows = list(csv.DictReader(open(tmp_path / "loc.single.csv")))
    assert len(rows) == 2 and all(np.isfinite(float(r["loc_err_m"])) and 0 < float(r["score"]) <= 1 for r in rows)
    # scene supervision for a whole-panorama net is refused in one line
    code, _, err = run_cli(capsys, "train", "slice", "--root", ROOT, "--city", "SynthA", "--config", "tiny-pano",
                           "--supervision", "scene", "--epochs", 1, "--out", tmp_path / "x.pt", "--no-progress")
    assert code != 0 and "--supervision camera" in err and len(err.strip().splitlines()) == 1
