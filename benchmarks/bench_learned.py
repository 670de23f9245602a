"""Benchmark (not a test): learned slice-pose inference, pairs batched vs pair by pair.

Run from the repository root (torch needed):

    .venv/bin/python benchmarks/bench_learned.py                  # shipped tiny weights, CPU
    .venv/bin/python benchmarks/bench_learned.py --device cuda --batch 32

What ``slicecli localize --estimator ccvpe --batch N`` does per chunk of N pairs: cut the n
slices, rotate the tile once per slice, one forward pass for all ``N x n`` slices, read the
poses back. The baseline, measured in the same run on the same pairs, is ``--batch 1`` (one
forward pass of n slices per pair, as before batching). The two must give the same poses
(checked). Inputs are random panoramas and tiles of the VIGOR sizes (1024 x 512, 640 px):
speed does not depend on the content. Medians over ``--repeats``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from slicecli.estimators import PairInput  # noqa: E402
from slicecli.learned.ccvpe.estimator import CCVPEEstimator  # noqa: E402
from slicecli.slicing import SliceConf  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=str(ROOT / "sample_data/models/slice_tiny.pt"))
    ap.add_argument("--pairs", type=int, default=16)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args()
    est = CCVPEEstimator({"weights": a.weights, "threads": a.threads, "device": a.device})
    rng = np.random.default_rng(0)
    items = [PairInput(f"q{i}", "t", rng.integers(0, 255, (512, 1024, 3), dtype=np.uint8),
                       rng.integers(0, 255, (640, 640, 3), dtype=np.uint8), 0.11, 2.5, 0.0, 50.0, SliceConf())
             for i in range(a.pairs)]

    def run(bs):
        out = []
        for k in range(0, len(items), bs):
            out += est.run_batch(items[k:k + bs])
        return out

    def timed(bs):
        run(bs)  # warm up (allocator, caches)
        ts = []
        for _ in range(a.repeats):
            t = time.perf_counter()
            run(bs)
            ts.append((time.perf_counter() - t) / len(items))
        return statistics.median(ts)

    t1, tb = timed(1), timed(a.batch)
    p1, pb = run(1), run(a.batch)
    same = max(float(np.abs(x.xy - y.xy).max()) for x, y in zip(p1, pb))
    print(f"ccvpe inference ({est.net.name}, n = 12, {a.device}, {a.threads} thread(s)): "
          f"batch 1 {1e3 * t1:.1f} ms/pair, batch {a.batch} {1e3 * tb:.1f} ms/pair -> {t1 / tb:.2f}x; "
          f"max |d xy| {same:.2g} px")


if __name__ == "__main__":
    main()
