"""Fuzzing every reader: random truncations and byte mutations of a valid file end in a valid
parse or a SlicecliError naming the file -- never another exception, never a hang.

Each reader gets a valid file of its format; hypothesis draws an edit (cut at a position,
overwrite a few bytes, insert a few bytes, duplicate a line); the reader must return, or raise
SlicecliError whose message names the file, within :data:`HANG_S` seconds (hypothesis'
``deadline`` only reports a slow example once it has finished, so it cannot catch a hang).
"""

import contextlib
import faulthandler
import json
import shutil
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from slicecli.errors import SlicecliError

SAMPLE = Path(__file__).resolve().parents[1] / "sample_data" / "vigor_synth"
FUZZ = settings(max_examples=60, deadline=5000, suppress_health_check=[HealthCheck.function_scoped_fixture])


@st.composite
def edits(draw):
    """A function bytes -> bytes: one of truncate / overwrite / insert / duplicate a line."""
    kind = draw(st.sampled_from(["cut", "overwrite", "insert", "dupline", "several"]))
    pos = draw(st.floats(0, 1))
    junk = draw(st.binary(min_size=1, max_size=8))
    k = draw(st.integers(1, 6))

    def apply(b: bytes) -> bytes:
        if not b:
            return junk
        i = min(len(b) - 1, int(pos * len(b)))
        if kind == "cut":
            return b[:i]
        if kind == "overwrite":
            return b[:i] + junk + b[i + len(junk):]
        if kind == "insert":
            return b[:i] + junk + b[i:]
        if kind == "dupline":
            lines = b.split(b"\n")
            j = min(len(lines) - 1, int(pos * len(lines)))
            return b"\n".join(lines[:j + 1] + [lines[j]] + lines[j + 1:])
        out = bytearray(b)
        for m in range(k):
            out[(i + 7919 * m) % len(out)] = junk[m % len(junk)]
        return bytes(out)

    return apply


#: Seconds one reader call may take (each returns in milliseconds on the files below).
HANG_S = 10.0


class ReaderHang(BaseException):
    """A reader ran past HANG_S. A BaseException, like KeyboardInterrupt, so that a reader's own
    ``except Exception`` cannot turn it into a SlicecliError and hide the hang."""


@contextlib.contextmanager
def hang_guard():
    """Fail with ReaderHang once the body has run :data:`HANG_S` s (SIGALRM: the Python code of a
    reader is interrupted between bytecodes; a flag catches a reader that swallows even that).
    A hang inside C code holding the interpreter cannot be interrupted: for it, faulthandler
    prints every thread's stack and ends the run at 3 x HANG_S, instead of a silent hang."""
    fired = []

    def fire(signum, frame):
        fired.append(True)
        raise ReaderHang(f"the reader still ran after {HANG_S:g} s")

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, HANG_S)
    faulthandler.dump_traceback_later(3 * HANG_S, exit=True, file=sys.__stderr__)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        faulthandler.cancel_dump_traceback_later()
        signal.signal(signal.SIGALRM, old)
    if fired:
        raise ReaderHang(f"the reader still ran after {HANG_S:g} s (and swallowed the alarm)")


def _check(fn, path):
    """Run the reader under :func:`hang_guard`: fine, or a SlicecliError that names ``path``."""
    try:
        with hang_guard():
            fn()
    except SlicecliError as exc:
        assert Path(path).name in str(exc), str(exc)


def test_the_hang_guard_fails_a_reader_that_sleeps_or_spins(monkeypatch):
    """A reader that sleeps, one that loops in Python, and one that turns every Exception into
    a SlicecliError naming the file: each fails with ReaderHang at HANG_S, not at its end."""
    monkeypatch.setattr(sys.modules[__name__], "HANG_S", 0.3)

    def spin():
        while True:
            pass

    def hides():
        try:
            time.sleep(30)
        except Exception:  # noqa: BLE001 - what a careless reader does
            raise SlicecliError("could not read x.csv") from None

    def swallows():
        try:
            time.sleep(30)
        except BaseException:  # noqa: BLE001
            pass

    for reader in (lambda: time.sleep(30), spin, hides, swallows):
        t0 = time.monotonic()
        with pytest.raises(ReaderHang):
            _check(reader, "x.csv")
        assert time.monotonic() - t0 < 5
    _check(lambda: None, "x.csv")  # a reader that returns: no alarm left behind
    time.sleep(0.5)


# ------------------------------------------------------------------ the dataset
@pytest.fixture(scope="module")
def city(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz") / "data"
    shutil.copytree(SAMPLE / "SynthB", root / "SynthB", ignore=shutil.ignore_patterns("depth"))
    shutil.copytree(SAMPLE / "splits" / "SynthB", root / "splits" / "SynthB")
    return root


@FUZZ
@given(edit=edits())
def test_vigor_split(city, edit):
    from slicecli.datasets.vigor import read_split

    p = city / "splits" / "SynthB" / "same_area_balanced_test.txt"
    good = p.read_bytes()
    try:
        p.write_bytes(edit(good))
        _check(lambda: read_split(city, "SynthB", "same_area_test", check_images=False), p)
    finally:
        p.write_bytes(good)


@FUZZ
@given(edit=edits())
def test_satellite_list(city, edit):
    from slicecli.datasets.vigor import read_satellite_list

    p = city / "splits" / "SynthB" / "satellite_list.txt"
    good = p.read_bytes()
    try:
        p.write_bytes(edit(good))
        _check(lambda: read_satellite_list(city, "SynthB"), p)
    finally:
        p.write_bytes(good)


# ------------------------------------------------------------------ project files
def _valid_poses(path):
    from slicecli.formats import write_slice_poses

    rng = np.random.default_rng(0)
    write_slice_poses(path, [(f"q{i}", "t", rng.uniform(0, 640, (12, 2)), rng.uniform(0, 360, 12), rng.uniform(0, 1, 12))
                             for i in range(4)])
    return path.read_bytes()


@FUZZ
@given(edit=edits())
def test_slice_poses_csv(tmp_path, edit):
    from slicecli.formats import read_slice_poses

    p = tmp_path / "poses.csv"
    good = _valid_poses(p)
    p.write_bytes(edit(good))
    _check(lambda: read_slice_poses(p), p)
    _check(lambda: read_slice_poses(p, skip_bad=True), p)


@FUZZ
@given(edit=edits())
def test_retrieval_csv(tmp_path, edit):
    from slicecli.retrieval import read_retrieval

    p = tmp_path / "RET.csv"
    good = b"query_id,rank,ref_id,score\n" + b"".join(
        f"q{i},{r},satellite_{i}_{r}.png,{0.9 - 0.1 * r!r}\n".encode() for i in range(4) for r in range(1, 4))
    p.write_bytes(edit(good))
    _check(lambda: read_retrieval(p), p)


@FUZZ
@given(edit=edits())
def test_gps_csv(tmp_path, edit):
    from slicecli.retrieval.gps import read_gps_csv

    p = tmp_path / "gps.csv"
    good = b"query_id,lat,lon\n" + b"".join(f"q{i},{40 + i / 1000!r},{-75 - i / 1000!r}\n".encode() for i in range(5))
    p.write_bytes(edit(good))
    _check(lambda: read_gps_csv(p, [f"q{i}" for i in range(5)]), p)


@FUZZ
@given(edit=edits())
def test_pairs_csv(city, tmp_path, edit):
    from slicecli.datasets.vigor import read_split
    from slicecli.localize.pairs import read_pairs

    sp = read_split(city, "SynthB", "same_area_test", check_images=False)
    p = tmp_path / "pairs.csv"
    good = b"query_id,ref_id,rank\n" + b"".join(f"{q.query_id},{q.positive.name},1\n".encode() for q in sp.queries[:5])
    p.write_bytes(edit(good))
    _check(lambda: read_pairs(p, sp), p)


@FUZZ
@given(edit=edits())
def test_localization_csv_for_the_report(tmp_path, edit):
    from slicecli.report import read_table

    p = tmp_path / "LOC.csv"
    good = (b"query_id,ref_id,x,y,heading,lg_nfa,n_inliers,inliers,accepted,rank,loc_err_m,positive\n"
            + b"".join(f"q{i},t{i},1.5,2.5,30.0,{-i!r},5,0;1;2;3;4,true,1,{0.5 * i!r},true\n".encode() for i in range(5)))
    p.write_bytes(edit(good))
    _check(lambda: read_table(p, "localization CSV", required=("query_id", "ref_id", "lg_nfa", "rank", "loc_err_m"),
                              numeric=("lg_nfa", "rank", "loc_err_m")), p)


@FUZZ
@given(edit=edits())
def test_null_model_json(tmp_path, edit):
    from slicecli.nullmodel import BackgroundModel

    p = tmp_path / "null.json"
    BackgroundModel.default().save(p)
    good = p.read_bytes()
    p.write_bytes(edit(good))
    _check(lambda: BackgroundModel.load(p), p)


@FUZZ
@given(edit=edits())
def test_recipe_toml(tmp_path, edit):
    from slicecli.recipe import load

    p = tmp_path / "r.toml"
    good = (Path(__file__).resolve().parents[1] / "recipes" / "sample.toml").read_bytes()
    p.write_bytes(edit(good))
    _check(lambda: load(p), p)


@FUZZ
@given(edit=edits())
def test_pose3dof_npy(tmp_path, edit):
    from slicecli.interop import import_dir

    d = tmp_path / "Pose3DoF"
    d.mkdir(exist_ok=True)
    p = d / "q0.npy"
    arr = np.zeros((12, 4))
    arr[:, 2] = 1.0
    np.save(p, arr)
    p.write_bytes(edit(p.read_bytes()))
    _check(lambda: import_dir(__import__("slicecli.interop", fromlist=["ImportConf"]).ImportConf(), d, tmp_path / "o.csv"), p)


@FUZZ
@given(edit=edits())
def test_depth_npy(tmp_path, edit):
    from slicecli.datasets.vigor import load_depth

    p = tmp_path / "d.npy"
    np.save(p, np.ones((8, 16), np.float32))
    p.write_bytes(edit(p.read_bytes()))
    _check(lambda: load_depth(p), p)


@FUZZ
@given(edit=edits())
def test_tile_png_and_panorama_jpeg(tmp_path, edit):
    import cv2

    from slicecli.images import read_image

    rng = np.random.default_rng(0)
    for name in ("t.png", "p.jpg"):
        p = tmp_path / name
        cv2.imwrite(str(p), rng.integers(0, 255, (16, 32, 3), dtype=np.uint8))
        p.write_bytes(edit(p.read_bytes()))
        _check(lambda: read_image(p, "tile"), p)  # noqa: B023 (called in this iteration)


@settings(max_examples=25, deadline=10000, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edit=edits())
def test_checkpoint(tmp_path, edit):
    torch = pytest.importorskip("torch")
    from slicecli.learned.ccvpe.model import load_ccvpe

    p = tmp_path / "w.pt"
    src = Path(__file__).resolve().parents[1] / "sample_data" / "models" / "slice_tiny.pt"
    p.write_bytes(edit(src.read_bytes()))
    del torch
    _check(lambda: load_ccvpe(p), p)


def test_a_json_journal_line_torn_anywhere_is_tolerated_or_named(tmp_path):
    """The journal is read on --resume: every prefix of a valid journal reads."""
    from slicecli.localize.journal import read_journal

    p = tmp_path / "LOC.journal.jsonl"
    lines = [json.dumps({"journal_settings": {"a": 1}})] + [json.dumps({"query_id": f"q{i}", "ref_id": "t", "xy": [[1.0, 2.0]]})
                                                            for i in range(3)]
    full = ("\n".join(lines) + "\n").encode()
    for cut in range(0, len(full), 7):
        p.write_bytes(full[:cut])
        _check(lambda: read_journal(p), p)
