"""Benchmark (not a test): the parts of the cost model of docs/scale.md ("Localization on
images: the cost model"), each timed alone in this process, one thread.

    .venv/bin/python benchmarks/bench_costmodel.py --root DATA --city SynthC [--estimator bev-net]
        [--weights sample_data/models/bev_net.pt] [--queries 6] [--repeats 3] [--slices 12]

Per query (its first candidate tile: the positive), medians over queries x repeats, ms:

* ``Q_search``: the query's side of bev's search (slices, BEV templates, every template turned to
  every heading of the grid, their spectra; the panorama's single-shot search too);
* ``Q_truth``: the depth truth of the query's first pair (the layout's ``scene_points``: the depth
  decoded, its per-slice ground offsets computed), ``P_truth`` that of its other pairs (the depth
  decoded, the offsets kept: ``slicing.scene_offsets_cache``);
* ``Q_read``: decoding the panorama (and rolling it by the orientation noise);
* ``T_tile``: a tile's decoding, features and spectrum;
* ``P_pair``: one (query, tile) pair once both sides are made (contraction, inverse FFT, the
  refinements, the no-match read-out, the single shot).

The model: ``time per query(K) = Q + K (P + u T)`` with ``Q = Q_search + Q_truth - P_truth +
Q_read``, ``P = P_pair + P_truth``, ``u`` the share of a query's tiles not already in its worker's
cache. Not in it: the stage's own work (OSA-CVL, the journal, the outputs: ~1 ms per pair) and a
worker's start (~1-3 s: imports, the model). Heading window +-50 deg (45 deg of
noise + 5 deg margin), so 7 headings of 15 deg; the grid cells follow the tiles' footprint.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", required=True)
    ap.add_argument("--city", required=True)
    ap.add_argument("--split", default="same_area_test")
    ap.add_argument("--estimator", default="bev-net", choices=("bev", "bev-net"))
    ap.add_argument("--weights", default="sample_data/models/bev_net.pt")
    ap.add_argument("--queries", type=int, default=6)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--slices", type=int, default=12)
    a = ap.parse_args()
    for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[v] = "1"
    import cv2

    cv2.setNumThreads(1)
    from slicecli.datasets import get_layout, read_split
    from slicecli.estimators import PairInput, get_estimator
    from slicecli.estimators.bev import QueryViews
    from slicecli.images import read_image
    from slicecli.slicing import SliceConf

    conf = {"weights": a.weights, "threads": 1} if a.estimator == "bev-net" else {}
    est = get_estimator(a.estimator, conf)
    sp = read_split(a.root, a.city, a.split)
    info = sp.info
    layout = get_layout(info.layout)
    cam_h = float((info.meta or {}).get("camera_height_m", 2.5))
    sc = SliceConf(n=a.slices)
    times = {k: [] for k in ("Q_search", "Q_truth", "Q_read", "T_tile", "P_pair", "P_truth")}

    def timed(key, f, *args):
        t0 = time.perf_counter()
        out = f(*args)
        times[key].append(time.perf_counter() - t0)
        return out

    from slicecli import slicing
    from slicecli.cache import LRU
    from slicecli.slicing import roll_panorama

    def read_pano(q):
        return roll_panorama(read_image(q.pano_path, "panorama"), 30.0)

    def truth(q, pano, heading):
        return layout.scene_points(info, depth_path=q.depth_path, pano=pano, rotation=30.0, slicing=sc,
                                   heading=heading, camera_xy=(q.positive.x, q.positive.y), mpp=info.meters_per_pixel)

    def tile_side(m, q):
        return m.tile_features(read_image(q.positive.path, "tile"))

    def query_side(m, item, N):
        qv = QueryViews(m, item, est.conf.slice_size)
        qv.slices.spectra(N)
        qv.pano(m).spectra(N)
        return qv

    def pair(m, it, tf, qv):
        est.poses(it, m.match_search(tf, qv.slices, est.logit_scale))
        m.match_search(tf, qv.pano(m))

    for r in range(a.repeats + 1):  # the first round warms up (imports, oneDNN's kernels) and is dropped
        for q in sp.queries[: a.queries]:
            pano, heading = timed("Q_read", read_pano, q)
            if q.depth_path:
                slicing.scene_offsets_cache = LRU(1)  # the query's first pair: nothing kept
                timed("Q_truth", truth, q, pano, heading)
                timed("P_truth", truth, q, pano, heading)  # its other pairs: the depth decoded, its offsets kept
            item = PairInput(q.query_id, q.positive.name, pano, read_image(q.positive.path, "tile"),
                             info.meters_per_pixel, cam_h, 0.0, 50.0, sc)
            m = est._matcher(item)
            tf = timed("T_tile", tile_side, m, q)
            qv = timed("Q_search", query_side, m, item, tf.coarse.N)
            timed("P_pair", pair, m, item, tf, qv)
        if r == 0:
            for v in times.values():
                v.clear()
    med = {k: 1000.0 * statistics.median(v) for k, v in times.items() if v}
    print(f"{a.estimator}, {a.city}: {info.tile_size} px tiles at {info.meters_per_pixel} m/px, {a.slices} slices, "
          f"{a.queries} queries x {a.repeats} repeats, 1 thread; medians, ms")
    for k, v in med.items():
        print(f"  {k:9s} {v:8.1f}")
    Q = sum(med.get(k, 0.0) for k in ("Q_search", "Q_truth", "Q_read")) - med.get("P_truth", 0.0)
    P, T = med["P_pair"] + med.get("P_truth", 0.0), med["T_tile"]
    print(f"  Q = {Q:.1f}, P = {P:.1f}, T = {T:.1f}")
    for K in (1, 5, 20):
        print(f"  K = {K:2d}: {Q + K * (P + T):7.1f} ms per query with no tile cached, {Q + K * P:7.1f} with all cached")


if __name__ == "__main__":
    main()
