"""Benchmark (not a test): ``--estimator slice-loc`` on one query's K candidate tiles, seconds
per pair: fp32 ``mode=eager`` pair by pair (the issue-34 baseline) against ``mode=fast`` with
the pairs of the query grouped (its slices cut and ground-encoded once,
``SliceLocEstimator.run_many``), same run, interleaved.

    .venv/bin/python benchmarks/bench_sliceloc_group.py [--weights W.pt] [--candidates 5]
        [--slices 12] [--repeats 2] [--threads 2] [--onnx] [--bf16]

Pairs: the sample's first SynthA panorama with K of its tiles (256 px: the whole tile), prior
0, the estimator's CPU default of one pair per forward pass. Without ``--weights`` the net has
seeded random weights (speed does not depend on them; the agreement printed is then that of a
random net's near-flat heatmaps). ``--onnx`` adds ``mode=onnx`` grouped (its two graphs, the
ground encoder and the rest, exported first; needs onnxruntime). ``--bf16`` adds ``fast`` grouped under bfloat16 autocast
(``precision=bf16``; only where the CPU has bf16 units) -- timed, not a checked mode: its
agreement with fp32 on trained weights is issue 34's open item. Prints the median seconds per
pair of each, the ratios, and each variant's agreement with eager (argmax px in the 512 frame,
heading deg).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def angle_gap(a, b):
    """Heading differences (deg, in [-180, 180)) of two Pose3DoF arrays' (cos, sin) columns."""
    import numpy as np

    d = np.degrees(np.arctan2(a[:, 3], a[:, 2])) - np.degrees(np.arctan2(b[:, 3], b[:, 2]))
    return (d + 180.0) % 360.0 - 180.0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--candidates", type=int, default=5)
    ap.add_argument("--slices", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--onnx", action="store_true", help="add mode=onnx grouped (exported once, into a temporary folder)")
    a = ap.parse_args()
    for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[v] = str(a.threads)
    import cv2
    import numpy as np
    import torch

    torch.set_num_threads(a.threads)
    from slicecli.estimators import PairInput
    from slicecli.learned.sliceloc.estimator import SliceLocEstimator
    from slicecli.learned.sliceloc.model import SliceLocNet, load_sliceloc
    from slicecli.slicing import SliceConf

    if a.weights:
        net = load_sliceloc(a.weights, device="cpu")
    else:
        torch.manual_seed(0)
        net = SliceLocNet().eval()
    sample = REPO / "sample_data" / "vigor_synth" / "SynthA"
    pano = cv2.imread(str(sorted((sample / "panorama").glob("*.jpg"))[0]))
    tiles = [cv2.imread(str(t)) for t in sorted((sample / "satellite").glob("*.png"))[: a.candidates]]
    items = [PairInput("q0", f"t{k}", pano, t, 0.275, 2.5, 0.0, 50.0, SliceConf(n=a.slices)) for k, t in enumerate(tiles)]
    variants = {"eager, pair by pair": (SliceLocEstimator.from_net(net, mode="eager"), False),
                "fast, grouped": (SliceLocEstimator.from_net(net, mode="fast"), True)}
    if a.onnx:
        import tempfile

        tmp = Path(tempfile.mkdtemp(prefix="bench_sliceloc_group_"))
        w = a.weights or str(tmp / "seeded.pt")
        if not a.weights:
            torch.save(net.state_dict(), w)
        variants["onnx, grouped"] = (SliceLocEstimator({"weights": w, "mode": "onnx", "device": "cpu",
                                                        "export_dir": str(tmp), "threads": a.threads}), True)
    if a.bf16:
        est = SliceLocEstimator.from_net(net, mode="fast")
        est.precision = "bf16"
        variants["fast bf16, grouped"] = (est, True)
    for est, _ in variants.values():  # warm-up: oneDNN's kernels, the slicing maps
        est.run(items[0])
    times, outs = {k: [] for k in variants}, {}
    for _ in range(a.repeats):
        for name, (est, grouped) in variants.items():
            t0 = time.perf_counter()
            outs[name] = est.run_many(items) if grouped else [est.run(it) for it in items]
            times[name].append((time.perf_counter() - t0) / len(items))
    base = statistics.median(times["eager, pair by pair"])
    print(f"{a.candidates} candidates x {a.slices} slices, {a.threads} threads, {a.repeats} repeats, "
          f"{'weights ' + a.weights if a.weights else 'random weights'}")
    ref = [p.extra["pose3dof"] for p, _ in outs["eager, pair by pair"]]
    for name in variants:
        m = statistics.median(times[name])
        got = [p.extra["pose3dof"] for p, _ in outs[name]]
        px = max(float(np.abs(g[:, :2] - r[:, :2]).max()) for g, r in zip(got, ref))
        deg = max(float(np.abs(angle_gap(g, r)).max()) for g, r in zip(got, ref))
        print(f"  {name:20s} {m:7.2f} s per pair  {base / m:5.2f}x   vs eager: argmax max {px:.0f} px, heading max {deg:.3g} deg")


if __name__ == "__main__":
    main()
