"""import-poses --format slice-loc-npy: the rotation restoration of SPEC 5.4 and the public
slice order mapped onto this project's (public slice i = our slice (i + n/2) mod n, heading
o + 90 - 180)."""

import math

import numpy as np
import pandas as pd
import pytest

from _helpers import run_cli
from slicecli.interop import restore_slice_loc, slice_loc_poses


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


def test_public_order_maps_onto_ours_and_osa_finds_the_camera():
    """A camera at c facing psi, seen through the public pipeline: public slice i looks along
    psi + 180 + 360 i/n (its slice 0 is centred on panorama column 0, which faces backwards).
    After the conversion, our slice k looks along psi + 360 k/n, the headings are psi, and
    OSA-CVL puts the camera at c facing psi."""
    from slicecli import osa
    from slicecli.nullmodel import BackgroundModel

    n, c, psi = 12, np.array([230.0, 281.0]), 37.0
    a_pub = np.radians(psi + 180.0 + 360.0 * np.arange(n) / n)
    r = 40.0 + 3.0 * np.arange(n)
    pub_xy = c + r[:, None] * np.stack([np.sin(a_pub), -np.cos(a_pub)], axis=1)
    arr = to_rotated_frame(pub_xy, np.full(n, psi + 180.0), n)
    xy, hd = slice_loc_poses(arr)
    k = np.arange(n)
    np.testing.assert_allclose(xy, pub_xy[(k + n // 2) % n], atol=1e-9)
    d = (hd - psi) % 360.0
    assert np.all(np.minimum(d, 360.0 - d) < 1e-9)
    a_ours = np.radians(psi + 360.0 * k / n)  # our slice k's scene point lies along its azimuth
    along = (xy - c) @ np.array([[1.0, 0.0], [0.0, -1.0]])
    np.testing.assert_allclose(np.arctan2(along[:, 0], along[:, 1]) % (2 * np.pi), a_ours % (2 * np.pi), atol=1e-9)
    res = osa.estimate(xy, hd, null=BackgroundModel.default())
    np.testing.assert_allclose(res.xy, c, atol=1e-6)
    assert res.heading == pytest.approx(psi, abs=1e-9) and res.accepted
    # the tile frame: the 512 frame is the centre 640 of an 800-px tile, resized
    xy_t, _ = slice_loc_poses(arr, tile_size=800.0, crop=640.0)
    np.testing.assert_allclose(xy_t, xy * 1.25 + 80.0, atol=1e-9)
    with pytest.raises(Exception, match="even"):
        slice_loc_poses(arr[:11])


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
    k = (np.arange(12) + 6) % 12  # our slice k is public slice k + n/2, heading 180 less
    for q, (xy, hd) in truth.items():
        sub = df[df.query_id == q].sort_values("slice")
        np.testing.assert_allclose(sub[["x", "y"]].to_numpy(), xy[k], atol=1e-5)
        d = (sub["heading"].to_numpy() - (hd[k] - 180.0)) % 360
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
