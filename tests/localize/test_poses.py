"""`slicecli localize --slice-poses`: outputs, filtering, and every kind of bad input."""

import math
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from _helpers import consistent_slices, run_cli, write_poses
from slicecli import osa
from slicecli.localize.poses import LocalizeConf, main, sidecar_path


def good_rows(qid="q1", cam=(300, 300), psi=20.0, n=8, seed=0, ref=None):
    rng = np.random.default_rng(seed)
    pts = consistent_slices(cam, psi, n, rng.uniform(40, 150, n))
    return [[qid, k, f"{pts[k, 0]:.6f}", f"{pts[k, 1]:.6f}", psi] + ([ref] if ref else []) for k in range(n)]


def test_outputs_match_the_core_and_schema(tmp_path, capsys):
    rows = good_rows("a", seed=1) + good_rows("b", cam=(100, 500), psi=300, n=12, seed=2)
    rng = np.random.default_rng(3)
    rows += [["c", k, *rng.uniform(0, 640, 2).round(3), round(float(rng.uniform(0, 360)), 3)] for k in range(6)]
    src = write_poses(tmp_path / "poses.csv", rows)
    out = tmp_path / "loc.csv"
    code, _, err = run_cli(capsys, "localize", "--slice-poses", src, "--out", out)
    assert code == 0, err
    df = pd.read_csv(out, dtype={"query_id": str, "ref_id": str}, keep_default_na=False)
    assert list(df.columns) == ["query_id", "ref_id", "x", "y", "heading", "lg_nfa", "n_inliers", "inliers", "accepted"]
    assert df["query_id"].tolist() == ["a", "b", "c"]
    side = pd.read_csv(sidecar_path(out), dtype={"query_id": str}, keep_default_na=False)
    assert list(side.columns) == ["query_id", "ref_id", "slice", "theta", "inlier", "accepted"]
    assert len(side) == 8 + 12 + 6
    # the values are the core's
    for qid, n in (("a", 8), ("b", 12), ("c", 6)):
        sub = [r for r in rows if r[0] == qid]
        assert len(sub) == n  # every slice of the query has its row
        xy = np.array([[float(r[2]), float(r[3])] for r in sub])
        hd = np.array([float(r[4]) for r in sub])
        res = osa.estimate(xy, hd)
        row = df[df.query_id == qid].iloc[0]
        assert row.x == pytest.approx(res.xy[0], abs=1e-6) and row.y == pytest.approx(res.xy[1], abs=1e-6)
        assert row.lg_nfa == pytest.approx(res.lg_nfa, abs=1e-6)
        assert row.n_inliers == res.inliers.sum()
        assert str(row.inliers) == ";".join(map(str, np.flatnonzero(res.inliers)))
        assert row.accepted == bool(res.accepted)
        th = side[side.query_id == qid]["theta"].to_numpy()
        np.testing.assert_allclose(th, res.theta, atol=1e-6)
    assert df.set_index("query_id").loc["a", "accepted"] and df.set_index("query_id").loc["b", "accepted"]


def test_filter_keeps_accepted_and_reports_dropped(tmp_path, capsys):
    rng = np.random.default_rng(5)
    rows = good_rows("good", seed=4)
    rows += [["noise", k, *rng.uniform(0, 640, 2).round(2), round(float(rng.uniform(0, 360)), 2)] for k in range(12)]
    src = write_poses(tmp_path / "p.csv", rows)
    out = tmp_path / "f.csv"
    code, _, err = run_cli(capsys, "localize", "--slice-poses", src, "--out", out, "--filter")
    assert code == 0
    df = pd.read_csv(out)
    assert df["query_id"].tolist() == ["good"]
    assert "dropped 1" in err
    # tau: a stricter threshold drops more
    code, _, err = run_cli(capsys, "localize", "--slice-poses", src, "--out", out, "--filter", "--tau", "-1000")
    assert code == 0 and len(pd.read_csv(out)) == 0 and "dropped 2" in err


def test_inf_lg_nfa_is_written_as_inf(tmp_path):
    cam = np.array([300.0, 200.0])
    pts = consistent_slices(cam, 10.0, 4, np.full(4, -50.0))  # every point behind the camera
    src = write_poses(tmp_path / "p.csv", [["z", k, pts[k, 0], pts[k, 1], 10.0] for k in range(4)])
    out = main({}, src, tmp_path / "o.csv")
    text = out.read_text().splitlines()[1].split(",")
    assert text[5] == "inf" and text[8] == "false" and text[7] == "" and text[6] == "0"


def test_ref_id_groups_and_null_file(tmp_path, capsys):
    rows = good_rows("q", ref="tileA", seed=7) + good_rows("q", ref="tileB", cam=(200, 200), seed=8)
    src = write_poses(tmp_path / "p.csv", rows, header="query_id,slice,x,y,heading,ref_id")
    null = tmp_path / "null.json"
    null.write_text('{"x1": 40.0, "y1": 0.006, "x2": 120.0, "y2": 0.0005}')
    out = tmp_path / "o.csv"
    code, _, err = run_cli(capsys, "localize", "--slice-poses", src, "--out", out, "--null", null)
    assert code == 0, err
    df = pd.read_csv(out)
    assert df["ref_id"].tolist() == ["tileA", "tileB"]
    default = pd.read_csv(main({}, src, tmp_path / "d.csv"))
    assert not np.allclose(df["lg_nfa"], default["lg_nfa"])  # the model file is used


BAD = {
    "missing column": ("query_id,slice,x,heading\nq,0,1,2\n", "missing column(s) y"),
    "non-numeric": ("query_id,slice,x,y,heading\nq,0,1,2,3\nq,1,abc,2,3\nq,2,1,2,3\n", "line 3, query q: column 'x' is not a number"),
    "nan": ("query_id,slice,x,y,heading\nq,0,1,2,3\nq,1,nan,2,3\nq,2,1,2,3\n", "line 3, query q: column 'x' is not finite"),
    "inf": ("query_id,slice,x,y,heading\nq,0,1,2,inf\nq,1,5,2,3\nq,2,1,2,3\n", "line 2, query q: column 'heading' is not finite"),
    "bad slice": ("query_id,slice,x,y,heading\nq,0.5,1,2,3\n", "column 'slice' is not an integer"),
    "duplicate slice": ("query_id,slice,x,y,heading\nq,0,1,2,3\nq,1,5,2,3\nq,1,1,8,3\nq,2,4,4,4\n",
                        "query q: duplicate slice 1 (lines 3 and 4)"),
    "missing slice": ("query_id,slice,x,y,heading\nq,0,1,2,3\nq,1,5,2,3\nq,3,1,8,3\n", "query q: slices must be 0..2 for 3 rows: missing slice(s) 2"),
    "too few": ("query_id,slice,x,y,heading\nq,0,1,2,3\nq,1,5,2,3\n", "query q: 2 slice(s); OSA-CVL needs at least 3"),
    "identical points": ("query_id,slice,x,y,heading\nq,0,7,7,3\nq,1,7,7,3\nq,2,7,7,3\n", "query q: all 3 scene points are identical"),
    "ragged": ("query_id,slice,x,y,heading\nq,0,1,2,3\nq,1,5,2\n", "line 3: expected 5 fields, got 4"),
    "header only": ("query_id,slice,x,y,heading\n", "no data rows"),
    "empty": ("", "empty slice-pose CSV"),
    "whitespace": ("\n  \n", "empty slice-pose CSV"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_one_line_error_no_output(tmp_path, capsys, case):
    content, fragment = BAD[case]
    src = tmp_path / "poses.csv"
    src.write_text(content)
    out = tmp_path / "loc.csv"
    code, stdout, err = run_cli(capsys, "localize", "--slice-poses", src, "--out", out)
    assert code != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ") and str(src) in lines[0] and fragment in lines[0], lines[0]
    assert "Traceback" not in err
    assert not out.exists() and not sidecar_path(out).exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".loc")]  # no temp files left


def test_binary_and_missing_files(tmp_path, capsys):
    binf = tmp_path / "poses.npy"
    np.save(binf, np.zeros((3, 4)))
    code, _, err = run_cli(capsys, "localize", "--slice-poses", binf, "--out", tmp_path / "o.csv")
    assert code != 0 and "binary data" in err and str(binf) in err
    latin = tmp_path / "latin.csv"
    latin.write_bytes("query_id,slice,x,y,heading\nq\xe9,0,1,2,3\n".encode("latin-1"))
    code, _, err = run_cli(capsys, "localize", "--slice-poses", latin, "--out", tmp_path / "o.csv")
    assert code != 0 and "not a UTF-8 text" in err
    code, _, err = run_cli(capsys, "localize", "--slice-poses", tmp_path / "nope.csv", "--out", tmp_path / "o.csv")
    assert code != 0 and "not found" in err and "nope.csv" in err
    code, _, err = run_cli(capsys, "localize", "--slice-poses", tmp_path, "--out", tmp_path / "o.csv")
    assert code != 0


def test_existing_output_survives_a_failed_run(tmp_path, capsys):
    src = write_poses(tmp_path / "p.csv", good_rows("a"))
    out = tmp_path / "loc.csv"
    assert run_cli(capsys, "localize", "--slice-poses", src, "--out", out)[0] == 0
    before = out.read_text(), sidecar_path(out).read_text()
    bad = tmp_path / "bad.csv"
    bad.write_text("query_id,slice,x,y,heading\nq,0,1,2,3\n")
    assert run_cli(capsys, "localize", "--slice-poses", bad, "--out", out)[0] != 0
    assert (out.read_text(), sidecar_path(out).read_text()) == before


def test_skip_bad_skips_and_counts(tmp_path, capsys):
    rows = good_rows("ok", seed=3) + [["broken", 0, 1, 2, 3], ["broken", 1, "x", 2, 3], ["broken", 2, 4, 4, 4]]
    rows += [["short", 0, 1, 2, 3], ["short", 1, 4, 5, 6]]
    src = write_poses(tmp_path / "p.csv", rows)
    out = tmp_path / "o.csv"
    code, _, err = run_cli(capsys, "localize", "--slice-poses", src, "--out", out, "--skip-bad")
    assert code == 0
    assert pd.read_csv(out)["query_id"].tolist() == ["ok"]
    assert "2 skipped" in err and "broken" in err and "short" in err


def test_debug_shows_traceback_and_plain_run_does_not(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("query_id,slice,x,y,heading\nq,0,1,2,3\n")
    cmd = [sys.executable, "-m", "slicecli.cli", "localize", "--slice-poses", str(bad), "--out", str(tmp_path / "o.csv")]
    plain = subprocess.run(cmd, capture_output=True, text=True)
    assert plain.returncode == 2 and "Traceback" not in plain.stderr
    assert len(plain.stderr.strip().splitlines()) == 1
    dbg = subprocess.run(cmd + ["--debug"], capture_output=True, text=True)
    assert dbg.returncode != 0 and "Traceback" in dbg.stderr and "SlicecliError" in dbg.stderr


def test_conf_rejects_unknown_keys():
    from slicecli.errors import SlicecliError

    with pytest.raises(SlicecliError, match="unknown localize setting"):
        LocalizeConf.from_dict({"tua": 0})
    assert LocalizeConf.from_dict({"tau": -1}).tau == -1


def test_large_batch_uses_one_pass_and_matches(tmp_path):
    # 600 queries exercise the compiled backend; the output equals the numpy backend's
    rng = np.random.default_rng(11)
    rows = []
    for q in range(600):
        rows += good_rows(f"q{q}", cam=tuple(rng.uniform(100, 500, 2)), psi=float(rng.uniform(0, 360)), n=12, seed=q)
    src = write_poses(tmp_path / "p.csv", rows)
    a = pd.read_csv(main({"backend": "numba"}, src, tmp_path / "a.csv"))
    b = pd.read_csv(main({"backend": "numpy"}, src, tmp_path / "b.csv"))
    np.testing.assert_allclose(a[["x", "y", "heading", "lg_nfa"]], b[["x", "y", "heading", "lg_nfa"]], atol=1e-5)
    assert a["accepted"].all() and math.isfinite(a["lg_nfa"].max())
