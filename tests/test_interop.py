"""import-poses --format slice-loc-npy: the rotation restoration of SPEC 5.4."""

import math

import numpy as np
import pandas as pd
import pytest

from _helpers import run_cli
from slicecli.interop import restore_slice_loc


def to_rotated_frame(xy, heading, n, frame=512.0):
    """Inverse of the restoration, written out independently: what the public code would store."""
    c0 = frame / 2
    out = np.zeros((n, 4))
    for i in range(n):
        w = (360.0 * i / n + 90.0) % 360.0 or 360.0
        t = math.radians(-w)
        R = np.array([[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]])
        out[i, :2] = R.T @ (xy[i] - c0) + c0  # R is orthonormal: its inverse is its transpose
        o = math.radians(heading[i] - 90.0)
        out[i, 2:] = math.cos(o), math.sin(o)
    return out


def test_restoration_closed_form():
    # slice 0 of 12: w = 90, t = -90 deg: (a, b) -> (cos t a + sin t b, -sin t a + cos t b) = (-b, a)
    arr = np.array([[266.0, 256.0, 1.0, 0.0], [256.0, 256.0, 0.0, 1.0], [256.0, 256.0, -1.0, 0.0]]
                   + [[256.0, 256.0, 1.0, 0.0]] * 9)
    xy, hd = restore_slice_loc(arr)
    np.testing.assert_allclose(xy[0], [256.0, 266.0], atol=1e-12)
    # orientation o = atan2(sin, cos); heading = o + 90
    assert hd[0] == pytest.approx(90.0) and hd[1] == pytest.approx(180.0) and hd[2] == pytest.approx(270.0)
    # slice 9 of 12: 360*9/12 + 90 = 360 -> wraps to 360 (not 0): t = -360, the identity
    arr2 = arr.copy()
    arr2[9, :2] = [300.0, 200.0]
    xy2, _ = restore_slice_loc(arr2)
    np.testing.assert_allclose(xy2[9], [300.0, 200.0], atol=1e-9)


def test_import_round_trip_cli(tmp_path, capsys):
    rng = np.random.default_rng(0)
    src = tmp_path / "Pose3DoF"
    src.mkdir()
    truth = {}
    for q in ("panoA", "panoB"):
        xy = rng.uniform(50, 450, (12, 2))
        hd = rng.uniform(0, 360, 12)
        np.save(src / f"{q}.npy", to_rotated_frame(xy, hd, 12))
        truth[q] = (xy, hd)
    out = tmp_path / "poses.csv"
    code, _, err = run_cli(capsys, "import-poses", "--format", "slice-loc-npy", src, "--out", out)
    assert code == 0, err
    df = pd.read_csv(out)
    assert list(df.columns) == ["query_id", "slice", "x", "y", "heading"]
    for q, (xy, hd) in truth.items():
        sub = df[df.query_id == q].sort_values("slice")
        np.testing.assert_allclose(sub[["x", "y"]].to_numpy(), xy, atol=1e-5)
        d = (sub["heading"].to_numpy() - hd) % 360
        assert np.all(np.minimum(d, 360 - d) < 1e-5)
    # rescaled to a 640-px tile
    out2 = tmp_path / "p640.csv"
    assert run_cli(capsys, "import-poses", src, "--out", out2, "--tile-size", 640)[0] == 0
    df2 = pd.read_csv(out2)
    np.testing.assert_allclose(df2[["x", "y"]].to_numpy(), df[["x", "y"]].to_numpy() * 640 / 512, atol=1e-5)
    # and the result feeds localize directly
    assert run_cli(capsys, "localize", "--slice-poses", out, "--out", tmp_path / "loc.csv")[0] == 0


@pytest.mark.parametrize("content, fragment", [
    (np.zeros((12, 3)), "expected an n x 4 array"),
    (np.zeros((2, 4)) + 1, "at least 3"),
    (np.full((12, 4), np.nan), "non-finite value in slice 0"),
    (b"garbage", "not a readable .npy array"),
])
def test_import_bad_files(tmp_path, capsys, content, fragment):
    src = tmp_path / "d"
    src.mkdir()
    bad = src / "bad.npy"
    if isinstance(content, bytes):
        bad.write_bytes(content)
    else:
        np.save(bad, content)
    np.save(src / "good.npy", to_rotated_frame(np.full((12, 2), 100.0) + np.arange(12)[:, None], np.zeros(12), 12))
    out = tmp_path / "o.csv"
    code, _, err = run_cli(capsys, "import-poses", src, "--out", out)
    assert code != 0 and fragment in err and "bad.npy" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    code, _, err = run_cli(capsys, "import-poses", src, "--out", out, "--skip-bad")
    assert code == 0 and "skipped 1" in err
    assert pd.read_csv(out)["query_id"].unique().tolist() == ["good"]


def test_import_missing_or_empty_dir(tmp_path, capsys):
    code, _, err = run_cli(capsys, "import-poses", tmp_path / "none", "--out", tmp_path / "o.csv")
    assert code != 0 and "directory not found" in err
    code, _, err = run_cli(capsys, "import-poses", tmp_path, "--out", tmp_path / "o.csv")
    assert code != 0 and "no .npy files" in err
