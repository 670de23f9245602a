"""Faults in every long stage: SIGKILL at a few points of synth, retrieve, train and run, then
the same command again: the final outputs equal an uninterrupted run's (slow: each case runs
the command a few times in a subprocess).

Kill points are events, not times: the command is killed as soon as a file it writes appears
(its first tile, the retrieval index, the first checkpoint, a stage record), so the test hits
the same phase on a fast or a slow machine.
"""

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_data" / "vigor_synth"


def cli(*args):
    return [sys.executable, "-m", "slicecli.cli", *map(str, args)]


def kill_when(cmd, appears, timeout=300):
    """Start ``cmd``; SIGKILL it once ``appears()`` is true. Returns True if the SIGKILL ended it
    (its return code says so), False if it finished first (even between the check and the kill)."""
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    t0 = time.time()
    try:
        while p.poll() is None:
            if appears():
                p.send_signal(signal.SIGKILL)
                p.wait()
                return p.returncode == -signal.SIGKILL
            if time.time() - t0 > timeout:
                raise TimeoutError(cmd)
            time.sleep(0.01)
        return False
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def run(cmd):
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 0, r.stderr
    return r


def digest(root, skip=()):
    out = {}
    for p in sorted(Path(root).rglob("*")):
        if p.is_file() and not any(s in p.name for s in skip):
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


SYNTH = ["synth", "--preset", "sample", "--seed", "11", "--no-progress", "--set", "world_size_m=200",
         "--set", "panos_per_city=4", "--set", "pano_width=256", "--set", "pano_height=128"]


def test_synth_killed_then_rerun_equals_an_uninterrupted_run(tmp_path):
    ref = tmp_path / "ref"
    run(cli(*SYNTH, "--out", ref))
    for name, appears in (("first tile", lambda d: any((d / "SynthA" / "satellite").glob("*.png"))
                           if (d / "SynthA" / "satellite").exists() else False),
                          ("second city", lambda d: (d / "SynthB").exists())):
        d = tmp_path / name.replace(" ", "_")
        killed = kill_when(cli(*SYNTH, "--out", d), lambda: appears(d))  # noqa: B023 (called in this iteration)
        assert killed, f"synth finished before the kill point ({name})"
        assert digest(d) != digest(ref), name  # a partial world is left: the rerun has work to do
        run(cli(*SYNTH, "--out", d))
        assert digest(d) == digest(ref), name


def test_retrieve_killed_then_rerun_equals_an_uninterrupted_run(tmp_path):
    args = ["retrieve", "--root", SAMPLE, "--city", "SynthB", "--encoder", "polar", "--topk", 5, "--no-progress"]
    run(cli(*args, "--out", tmp_path / "ref" / "RET.csv", "--index", tmp_path / "ref" / "t.faiss"))
    d = tmp_path / "k"
    d.mkdir()
    killed = kill_when(cli(*args, "--out", d / "RET.csv", "--index", d / "t.faiss"),
                       lambda: (d / "t.faiss").exists())
    assert killed, "retrieve finished before it was killed"
    run(cli(*args, "--out", d / "RET.csv", "--index", d / "t.faiss"))
    ref = digest(tmp_path / "ref", skip=(".faiss",))
    got = digest(d, skip=(".faiss",))
    # (metrics.json holds the run's timings; everything else must match byte for byte)
    assert {k: v for k, v in got.items() if "metrics" not in k} == {k: v for k, v in ref.items() if "metrics" not in k}


def test_train_killed_then_rerun_equals_an_uninterrupted_run(tmp_path):
    torch = pytest.importorskip("torch")
    args = ["train", "slice", "--root", SAMPLE, "--city", "SynthA", "--epochs", 3, "--set", "limit=4",
            "--set", "val_limit=2", "--threads", 1, "--no-progress"]
    run(cli(*args, "--out", tmp_path / "ref.pt"))
    w = tmp_path / "k.pt"
    assert kill_when(cli(*args, "--out", w), lambda: w.exists()), "training finished before its first checkpoint"
    assert torch.load(w, weights_only=True)["epoch"] < 2  # (checkpoints are atomic) the resume has epochs to do
    run(cli(*args, "--out", w, "--resume"))  # resume continues the per-epoch RNGs

    a, b = torch.load(w, weights_only=True), torch.load(tmp_path / "ref.pt", weights_only=True)
    assert a["epoch"] == b["epoch"] == 2
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in b["state_dict"])
    # without --resume the same command starts over and ends the same
    w2 = tmp_path / "k2.pt"
    assert kill_when(cli(*args, "--out", w2), lambda: w2.exists()), "training finished before its first checkpoint"
    assert torch.load(w2, weights_only=True)["epoch"] < 2  # the kill left an unfinished training
    run(cli(*args, "--out", w2))
    c = torch.load(w2, weights_only=True)
    assert all(torch.equal(c["state_dict"][k], b["state_dict"][k]) for k in b["state_dict"])


def test_run_killed_then_rerun_equals_an_uninterrupted_run(tmp_path):
    recipe = REPO / "recipes" / "sample.toml"
    fast = ["--set", 'localize.estimator="oracle"', "--set", "localize.topk=2", "--set", "retrieve.topk=2",
            "--no-print-report"]
    run(cli("run", recipe, "--out", tmp_path / "ref", *fast))
    ref = digest(tmp_path / "ref", skip=(".stage.json", ".meta.json", ".png", "metrics.json", "journal"))
    for name, appears in (("after retrieval", lambda d: any(d.glob("retrieve-*.stage.json"))),
                          ("inside localization", lambda d: any(d.glob("loc-*.journal.jsonl")))):
        d = tmp_path / name.replace(" ", "_")
        assert kill_when(cli("run", recipe, "--out", d, *fast), lambda: appears(d)), f"run finished first ({name})"  # noqa: B023
        assert not (d / "report.md").exists(), name  # killed before its end
        run(cli("run", recipe, "--out", d, *fast))
        got = digest(d, skip=(".stage.json", ".meta.json", ".png", "metrics.json", "journal"))
        assert got == ref, name
