"""Benchmark (not a test): seconds per pair of ``bev`` and ``bev-net`` on the same pairs, interleaved.

    .venv/bin/python benchmarks/bench_bevnet.py --root R --city C [--weights W.pt ...] [--pairs 8]
        [--repeats 3] [--threads 2]

Pairs: the first ``--pairs`` queries of ``same_area_test`` with their positive tile (a VIGOR-layout
city, e.g. V1: 640 px tiles at 0.11 m/px, 1024 x 512 panoramas), 12 slices, prior off by 30 deg,
window +-50 deg, no single shot. Per repeat each pair runs through bev then each bev-net
``--weights`` (repeatable: a path or a shipped model's name, e.g. ``--weights bev_net_v3 --weights
bev_net_v3_30m``, each searched at its checkpoint's range); prints the median wall and CPU
(``time.process_time``: all threads of this process) seconds per pair of each and their ratios to
bev, the same run's baseline. On a shared machine the wall time mostly measures the wait for a core;
the CPU time is what an idle machine's wall time would be with one thread.
"""

import argparse
import os
import statistics
import time


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", required=True)
    ap.add_argument("--city", required=True)
    ap.add_argument("--weights", action="append", default=None, help="repeatable (default: the shipped default)")
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[v] = str(a.threads)
    import cv2
    import torch

    cv2.setNumThreads(a.threads)
    torch.set_num_threads(a.threads)
    from slicecli.datasets import read_split
    from slicecli.estimators import PairInput, get_estimator
    from slicecli.images import read_image
    from slicecli.slicing import SliceConf

    sp = read_split(a.root, a.city, "same_area_test")
    cam_h = float((sp.info.meta or {}).get("camera_height_m", 2.5))
    items = [PairInput(q.query_id, q.positive.path.name, read_image(q.pano_path, "panorama"),
                       read_image(q.positive.path, "tile"), sp.info.meters_per_pixel, cam_h,
                       (q.heading_deg + 30.0) % 360.0, 50.0, SliceConf()) for q in sp.queries[:a.pairs]]
    from slicecli.models.catalog import DEFAULT_WEIGHTS

    ests = {"bev": get_estimator("bev", {})}
    for w in a.weights or [DEFAULT_WEIGHTS["bev-net"]]:  # get_estimator resolves a shipped model's name
        ests[f"bev-net {w}"] = get_estimator("bev-net", {"weights": w})
    wall = {k: [] for k in ests}
    cpu = {k: [] for k in ests}
    for _ in range(a.repeats):
        for it in items:
            for name, est in ests.items():
                t0, c0 = time.perf_counter(), time.process_time()
                est.run(it, single_shot=False)
                wall[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
    mw = {k: statistics.median(v) for k, v in wall.items()}
    mc = {k: statistics.median(v) for k, v in cpu.items()}
    for k in ests:
        print(f"{k}: median {mw[k]:.3f} s wall, {mc[k]:.3f} s CPU per pair ({len(wall[k])} runs, {a.threads} threads)")
    for k in list(ests)[1:]:
        print(f"{k} / bev: {mw[k] / mw['bev']:.2f}x wall, {mc[k] / mc['bev']:.2f}x CPU")


if __name__ == "__main__":
    main()
