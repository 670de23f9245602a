"""localize --slice-poses streams big files in chunks: the same bytes as the whole-file path,
the same errors (it hands irregular files to the checking reader), bounded memory."""

import filecmp
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from _helpers import run_cli
from slicecli.localize import poses as L

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def always_stream(monkeypatch):
    monkeypatch.setattr(L, "STREAM_MIN_BYTES", 0)
    monkeypatch.setattr(L, "STREAM_ROWS", 97)  # chunks that cut queries: the carry-over is exercised


def _poses(path, q=600, seed=0, mixed=False, refs=True, score=False, quoted=False):
    from slicecli.formats import write_slice_poses

    rng = np.random.default_rng(seed)
    recs = []
    for i in range(q):
        n = 8 if mixed and i % 7 == 0 else 12
        cam = rng.uniform(160, 480, 2)
        psi = rng.uniform(0, 360)
        az = np.radians(psi + 360.0 * np.arange(n) / n)
        xy = cam + rng.uniform(20, 120, (n, 1)) * np.stack([np.sin(az), -np.cos(az)], 1) + rng.normal(0, 4, (n, 2))
        if i % 5 == 0:
            xy = rng.uniform(0, 640, (n, 2))  # a wrong reference: mostly rejected
        ref = (f"tile,{i}" if quoted else f"t{i}") if refs else ""
        recs.append((f"q{i}", ref, xy, (psi + rng.normal(0, 3, n)) % 360, rng.uniform(0, 1, n) if score else None))
    return write_slice_poses(path, recs)


@pytest.fixture
def whole_file_reads(monkeypatch):
    """How often the whole-file (checking) reader ran: the streaming path never calls it, its
    fallback always does, so a count tells which path wrote the outputs."""
    from slicecli import formats

    calls = []
    real = formats.read_slice_poses

    def counting(*a, **kw):
        calls.append(a[0] if a else kw.get("path"))
        return real(*a, **kw)

    monkeypatch.setattr(formats, "read_slice_poses", counting)
    return calls


def _both(tmp_path, poses, *extra, reads=None, streams=True):
    """The outputs with streaming allowed, then with SLICECLI_NO_STREAM; with ``reads`` (the
    :func:`whole_file_reads` list), asserts the first run streamed (``streams``) or fell back
    to the checking reader, and the second read the whole file."""
    outs = []
    for name, env in (("s", None), ("o", "1")):
        if env:
            os.environ["SLICECLI_NO_STREAM"] = env
        n0 = len(reads) if reads is not None else 0
        try:
            out = tmp_path / name / "LOC.csv"
            outs.append(_run(poses, out, extra))
        finally:
            os.environ.pop("SLICECLI_NO_STREAM", None)
        if reads is not None:
            whole = len(reads) - n0
            assert whole == (0 if env is None and streams else 1), (name, whole)
    return outs


def _run(poses, out, extra):
    from slicecli.cli import main

    try:
        main(["localize", "--slice-poses", str(poses), "--out", str(out), *map(str, extra)])
        return 0, "", out
    except SystemExit as exc:
        return exc.code, "", out


@pytest.mark.parametrize("kw, extra", [
    ({}, []),
    ({"mixed": True, "score": True}, []),  # two slice counts (n = 8 and 12): per-n backends as before
    ({"refs": False}, ["--filter"]),
    ({"quoted": True}, ["--tau", "-1"]),
])
def test_streaming_writes_the_same_bytes(tmp_path, capsys, always_stream, whole_file_reads, kw, extra):
    poses = _poses(tmp_path / "p.csv", **kw)
    (c1, _, a), (c2, _, b) = _both(tmp_path, poses, *extra, reads=whole_file_reads)
    capsys.readouterr()
    assert c1 in (0, None) and c2 in (0, None)
    for f in ("LOC.csv", "LOC.slices.csv"):
        assert filecmp.cmp(a.parent / f, b.parent / f, shallow=False), f


def test_irregular_files_go_to_the_checking_reader(tmp_path, capsys, always_stream, whole_file_reads):
    poses = _poses(tmp_path / "p.csv", q=40)
    lines = poses.read_text().splitlines()
    _both(tmp_path / "regular", poses, reads=whole_file_reads)  # as written, a file of this size streams
    # the last four rows of q3 moved to the end: its rows not contiguous, still a valid file (moving
    # all of them, as this test once did, leaves them contiguous: the file streamed)
    q3 = [l for l in lines if l.startswith("q3,")][-4:]
    moved = tmp_path / "moved.csv"
    moved.write_text("\n".join([l for l in lines if l not in q3] + q3) + "\n")
    (c1, _, a), (c2, _, b) = _both(tmp_path, moved, reads=whole_file_reads, streams=False)
    assert c1 in (0, None) and filecmp.cmp(a, b, shallow=False)
    capsys.readouterr()
    # a malformed number: the same one-line error naming the line either way
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines[:20] + [lines[20].replace(",", ",x", 1)] + lines[21:]) + "\n")
    errs = []
    for env in (None, "1"):
        if env:
            os.environ["SLICECLI_NO_STREAM"] = env
        n0 = len(whole_file_reads)
        try:
            code, _, err = run_cli(capsys, "localize", "--slice-poses", bad, "--out", tmp_path / "e.csv")
        finally:
            os.environ.pop("SLICECLI_NO_STREAM", None)
        errs.append((code, err))
        assert len(whole_file_reads) == n0 + 1  # streaming handed the file over: the checking reader named it
    assert errs[0] == errs[1] and errs[0][0] != 0 and "line 21" in errs[0][1]
    assert not (tmp_path / "e.csv").exists()


@pytest.mark.slow
def test_memory_of_the_streaming_path_is_bounded(tmp_path):
    """100k queries x 12 slices: peak RSS well under the whole-file path's (measured 297 MiB vs
    1,067 MiB), and barely more than for 20k queries (the chunk, not the file, sets it)."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    from bench_scale import make_poses, run

    rss = {}
    for q in (20_000, 100_000):
        p = tmp_path / f"p{q}.csv"
        make_poses(p, q)
        rss[q] = run(p, tmp_path / f"o{q}" / "LOC.csv", {})[1]
    assert rss[100_000] < 450 and rss[100_000] - rss[20_000] < 120, rss
