"""Benchmark (not a test): the stages at VIGOR scale, and the executors.

Run from the repository root:

    .venv/bin/python benchmarks/bench_scale.py --queries 500000     # localize --slice-poses
    .venv/bin/python benchmarks/bench_scale.py --images              # image localize: executors
    .venv/bin/python benchmarks/bench_scale.py --journal 200000      # image localize: outputs

``--images``: image localization with bev on the sample's 60 retrieved pairs (SynthB, top-5) in
fresh processes, same run: local 1 worker, local ``--workers 2``, Ray 2 workers (a local Ray
started by the run, its start-up included); pairs/s of each against local 1 worker, the driver's
peak RSS (Ray's actors are not the driver's children, so theirs is not in it) and whether all
wrote the same bytes.

``--journal N``: the end of image localization -- every output written from a finished journal
of N pairs (real records of the sample, query ids renamed) -- at N/10 and N pairs: peak RSS of
each (bounded: the records stay on disk), against the stage at ``a90a596`` (every record in
memory; its code extracted with ``git archive``), same run, same bytes checked.

Default (``--queries``):
Writes a slice-pose CSV of ``--queries`` queries x 12 slices (oracle-like poses, full precision),
then runs ``slicecli localize --slice-poses`` twice in fresh processes, same run: the streaming
path (chunks of whole queries, pandas' C reader, outputs appended) and the whole-file path of
before (``SLICECLI_NO_STREAM=1``). Reports wall seconds and peak RSS of each (the child's
``ru_maxrss``), their ratio, and checks that both wrote the same bytes. Goals (issue 12): <= 30 s
and <= 1 GiB at 500k queries.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def make_poses(path, q, seed=0):
    """q queries x 12 slices, written in chunks (the writer itself must not need the memory)."""
    from slicecli.formats import float_text

    rng = np.random.default_rng(seed)
    with open(path, "w") as fh:
        fh.write("query_id,slice,x,y,heading,ref_id\n")
        for s in range(0, q, 20000):
            k = min(20000, q - s)
            cam = rng.uniform(160, 480, (k, 1, 2))
            psi = rng.uniform(0, 360, (k, 1))
            az = np.radians(psi + 30.0 * np.arange(12))
            d = rng.uniform(20, 120, (k, 12, 1))
            xy = cam + d * np.stack([np.sin(az), -np.cos(az)], -1) + rng.normal(0, 4, (k, 12, 2))
            hd = (psi + rng.normal(0, 3, (k, 12))) % 360
            lines = []
            for i in range(k):
                qid = f"q{s + i:07d}"
                for j in range(12):
                    lines.append(f"{qid},{j},{float_text(xy[i, j, 0])},{float_text(xy[i, j, 1])},{float_text(hd[i, j])},t\n")
            fh.write("".join(lines))


# The child's own peak RSS: Linux's VmHWM belongs to the process image, while ru_maxrss survives
# exec and starts at the forking parent's RSS (a child of a 2.5 GB pytest process read 2.5 GB).
PRINT_PEAK = ("import resource, sys\n"
              "def _peak_kb():\n"
              " try:\n"
              "  for l in open('/proc/self/status'):\n"
              "   if l.startswith('VmHWM:'):\n"
              "    return int(l.split()[1])\n"
              " except OSError:\n"
              "  pass\n"
              " return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
              "print('MAXRSS', _peak_kb(), file=sys.stderr)")


def run(poses, out, env_extra):
    cmd = [sys.executable, "-c",
           "import sys; from slicecli.cli import main\n"
           "try:\n main(sys.argv[1:])\nexcept SystemExit as e:\n pass\n" + PRINT_PEAK,
           "localize", "--slice-poses", str(poses), "--out", str(out)]
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT), **env_extra})
    wall = time.perf_counter() - t
    assert r.returncode == 0, r.stderr
    rss = int(next(l.split()[1] for l in r.stderr.splitlines() if l.startswith("MAXRSS"))) / 1024.0  # MiB
    return wall, rss


def _child(code: str, *args, tree: Path = ROOT):
    """Run ``code`` in a fresh interpreter on the package of ``tree``; (wall s, peak RSS MiB of
    that process, stdout)."""
    cmd = [sys.executable, "-c", code + "\n" + PRINT_PEAK, *map(str, args)]
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(tree)}, cwd=tree)
    wall = time.perf_counter() - t
    assert r.returncode == 0, r.stderr[-3000:]
    rss = int(next(l.split()[1] for l in r.stderr.splitlines() if l.startswith("MAXRSS"))) / 1024.0
    return wall, rss, r.stdout


SAMPLE = ROOT / "sample_data" / "vigor_synth"


def bench_images(tmp: Path):
    ret = tmp / "RET.csv"
    subprocess.run([sys.executable, "-m", "slicecli.cli", "retrieve", "--root", SAMPLE, "--city", "SynthB", "--topk",
                    "5", "--out", ret, "--no-progress"], check=True, capture_output=True, cwd=ROOT,
                   env={**os.environ, "PYTHONPATH": str(ROOT)})
    code = "import sys; from slicecli.cli import main\ntry:\n main(sys.argv[1:])\nexcept SystemExit as e:\n assert not e.code, e.code"
    rows, outs = [], []
    for name, extra in (("local, 1 worker", []), ("local, 2 workers", ["--workers", "2"]),
                        ("ray, 2 workers", ["--executor", "ray", "--workers", "2"])):
        out = tmp / name.replace(", ", "-").replace(" ", "") / "LOC.csv"
        wall, rss, _ = _child(code, "localize", "--root", SAMPLE, "--city", "SynthB", "--retrieval", ret, "--topk", 5,
                              "--estimator", "bev", "--no-progress", "--out", out, *extra)
        n = sum(1 for _ in open(out)) - 1
        rows.append((name, wall, n / wall, rss))
        outs.append(out)
    same = all(filecmp.cmp(outs[0].with_name(f), o.with_name(f), shallow=False) for o in outs[1:]
               for f in ("LOC.csv", "LOC.slices.csv", "LOC.poses.csv", "LOC.single.csv"))
    base = rows[0][2]
    for name, wall, pps, rss in rows:
        print(f"{name:17s}: {wall:6.1f} s, {pps:5.2f} pairs/s ({pps / base:.2f}x), driver peak RSS {rss:5.0f} MiB")
    print(f"outputs identical: {same}")


_WRITE = """
import json, sys, time
from pathlib import Path
from slicecli.datasets import read_split
journal, out, mode = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
sp = read_split(sys.argv[4], "SynthB", "same_area_test")
if mode == "old":  # the stage at a90a596: every record in memory, then its write_outputs
    from slicecli.localize_images import ImageLocalizeConf, output_paths, read_journal, write_outputs
    done = read_journal(journal)
    write_outputs(list(done.values()), ImageLocalizeConf(), sp.info, output_paths(out), sp, sys.argv[4], "SynthB",
                  "same_area_test", None, [], 0.0)
else:
    from slicecli.localize import ImageLocalizeConf, index_journal, output_paths
    from slicecli.localize.outputs import RunOutputs, write_outputs
    index = index_journal(journal)
    write_outputs(RunOutputs(journal, index, list(index), ImageLocalizeConf(), sp, output_paths(out),
                             {"root": sys.argv[4], "city": "SynthB", "split": "same_area_test", "pairs": None}))
"""


BASELINE_REV = "a90a596"  # main before the stage wrote its outputs from the journal (issue 12)


def bench_journal(tmp: Path, n: int):
    old_tree = tmp / "baseline"
    old_tree.mkdir()
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", BASELINE_REV, "slicecli"], check=True,
                         capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(old_tree)], input=tar, check=True)
    src = tmp / "src" / "LOC.csv"
    subprocess.run([sys.executable, "-m", "slicecli.cli", "localize", "--root", SAMPLE, "--city", "SynthB",
                    "--estimator", "bev", "--no-progress", "--out", src], check=True, capture_output=True, cwd=ROOT,
                   env={**os.environ, "PYTHONPATH": str(ROOT)})
    lines = src.with_name("LOC.journal.jsonl").read_text().splitlines()
    head, recs = lines[0], [json.loads(x) for x in lines[1:]]
    for size in (n // 10, n):
        j = tmp / f"j{size}" / "LOC.journal.jsonl"
        j.parent.mkdir()
        with open(j, "w") as fh:
            fh.write(head + "\n")
            for i in range(size):
                r = dict(recs[i % len(recs)])
                r["query_id"] = f"{r['query_id']}~{i // len(recs)}"
                fh.write(json.dumps(r) + "\n")
        wall, rss, _ = _child(_WRITE, j, j.with_name("LOC.csv"), "new", SAMPLE)
        w0, r0, _ = _child(_WRITE, j, j.with_name("old.csv"), "old", SAMPLE, tree=old_tree)
        same = all(filecmp.cmp(j.with_name("LOC" + e), j.with_name("old" + e), shallow=False)
                   for e in (".csv", ".slices.csv", ".poses.csv", ".single.csv"))
        print(f"{size:8d} pairs ({j.stat().st_size / 2**20:5.0f} MiB journal): outputs in {wall:5.1f} s, peak RSS "
              f"{rss:5.0f} MiB; at {BASELINE_REV} (every record in memory): {w0:5.1f} s, {r0:5.0f} MiB "
              f"({r0 / rss:.1f}x); same bytes: {same}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=500_000)
    ap.add_argument("--images", action="store_true", help="image localize: local 1 / 2 workers, Ray 2 workers")
    ap.add_argument("--journal", type=int, default=0, help="image localize: outputs of a journal of N pairs")
    a = ap.parse_args()
    if a.images or a.journal:
        with tempfile.TemporaryDirectory() as tmp:
            if a.images:
                bench_images(Path(tmp))
            if a.journal:
                bench_journal(Path(tmp), a.journal)
        return
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        poses = tmp / "poses.csv"
        t = time.perf_counter()
        make_poses(poses, a.queries)
        print(f"wrote {a.queries} queries x 12 slices ({poses.stat().st_size / 2**20:.0f} MiB) in {time.perf_counter() - t:.0f} s")
        ws, rs = run(poses, tmp / "s" / "LOC.csv", {})
        wo, ro = run(poses, tmp / "o" / "LOC.csv", {"SLICECLI_NO_STREAM": "1"})
        same = all(filecmp.cmp(tmp / "s" / f, tmp / "o" / f, shallow=False) for f in ("LOC.csv", "LOC.slices.csv"))
        print(f"streaming:  {ws:6.1f} s, peak RSS {rs:7.0f} MiB")
        print(f"whole-file: {wo:6.1f} s, peak RSS {ro:7.0f} MiB")
        print(f"ratio: {wo / ws:.2f}x faster, {ro / rs:.2f}x less memory; outputs identical: {same}")


if __name__ == "__main__":
    main()
