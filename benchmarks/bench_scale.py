"""Benchmark (not a test): `localize --slice-poses` at VIGOR scale, streaming vs whole-file.

Run from the repository root:

    .venv/bin/python benchmarks/bench_scale.py --queries 500000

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
import os
import resource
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


def run(poses, out, env_extra):
    cmd = [sys.executable, "-c",
           "import resource, sys; from slicecli.cli import main\n"
           "try:\n main(sys.argv[1:])\nexcept SystemExit as e:\n pass\n"
           "print('MAXRSS', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)",
           "localize", "--slice-poses", str(poses), "--out", str(out)]
    t = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT), **env_extra})
    wall = time.perf_counter() - t
    assert r.returncode == 0, r.stderr
    rss = int(next(l.split()[1] for l in r.stderr.splitlines() if l.startswith("MAXRSS"))) / 1024.0  # MiB
    return wall, rss


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=500_000)
    a = ap.parse_args()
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
