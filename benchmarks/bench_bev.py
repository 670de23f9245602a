"""Benchmark (not a test): slicing and the bev slice-pose estimator, against naive versions.

    .venv/bin/python benchmarks/bench_bev.py [--queries 8] [--naive-queries 2] [--root R --city C]

Single core (thread counts pinned to 1). Pairs: 640-px tiles at 0.11 m/px (VIGOR's scale) with
1024 x 512 panoramas; from a dataset in the VIGOR layout (--root, --city: each query with its
positive tile, e.g. a `slicecli synth --preset small` city) or, by default, flat textured
worlds rendered exactly (slicecli.synth.flat).

* slicing: ``make_slices`` (remap tables cached per geometry) against the naive way that
  rebuilds the tables for every panorama. Goal <= 10 ms per panorama (12 slices of 512 px).
* bev: 12 slices, heading window +-50 deg. The naive matcher runs OpenCV's masked normalised
  cross-correlation (TM_CCOEFF_NORMED with the footprint mask) at the fine resolution for every
  heading of a 5-degree grid, no coarse-to-fine. Goal <= 150 ms per query. Both report the
  median error of the slice camera positions on flat worlds, so the speed-up is not bought with
  accuracy.
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

cv2.setNumThreads(1)

from slicecli import slicing  # noqa: E402
from slicecli.estimators import PairInput  # noqa: E402
from slicecli.estimators.bev import BevConf, BevEstimator, local_normalise, match_channels, slice_bev_maps  # noqa: E402
from slicecli.slicing import SliceConf  # noqa: E402
from slicecli.synth import flat  # noqa: E402

MPP = 0.11


def pairs_flat(num, seed):
    rng = np.random.default_rng(seed)
    out = []
    for q in range(num):
        tile = flat.textured_tile(640, seed + q, grain=8, blur=3.0)
        cam = rng.uniform(240, 400, 2)
        heading = float(rng.uniform(-45, 45))
        out.append((flat.render_flat_pano(tile, cam, heading, MPP), tile, cam, heading))
    return out


def pairs_dataset(root, city, num):
    from slicecli.datasets.vigor import read_split

    sp = read_split(root, city, "same_area_test")
    return [(cv2.imread(str(q.pano_path)), cv2.imread(str(q.positive.path)), np.array([q.gt_x, q.gt_y]), 0.0)
            for q in sp.queries[:num]]


def naive_slices(pano, conf):
    """Rebuild the remap tables for every slice of every panorama (no caching)."""
    H, W = pano.shape[:2]
    rel_az, elev = slicing.slice_rays.__wrapped__(conf.size, conf.hfov, conf.vfov, conf.pitch)
    padded = np.concatenate([pano[:, -1:], pano, pano[:, :1]], axis=1)
    out = []
    for i in range(conf.n):
        mx = (np.mod(W / 2.0 + W * i / conf.n + W * rel_az / 360.0, W) + 1.0).astype(np.float32)
        my = ((90.0 - elev) * H / 180.0 - 0.5).astype(np.float32)
        out.append(cv2.remap(padded, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))
    return np.stack(out)


def naive_bev(pano, tile, conf: BevConf, sc: SliceConf, window=50.0, step=5.0):
    """Masked NCC (OpenCV) at the fine resolution, every heading of a 5-deg grid, per slice."""
    res = conf.res_m
    R = int(math.ceil(conf.range_m / res))
    S = tile.shape[0]
    Sc = int(round(S / (res / MPP)))
    small = cv2.resize(tile, (Sc, Sc), interpolation=cv2.INTER_AREA)
    img = np.ascontiguousarray(local_normalise(match_channels(small, conf.channels), np.ones((Sc, Sc), np.float32),
                                                conf.norm_sigma_m / res).transpose(1, 2, 0))
    img = cv2.copyMakeBorder(img, R, R, R, R, cv2.BORDER_CONSTANT)
    from dataclasses import replace

    sl = slicing.make_slices(pano, replace(sc, size=conf.slice_size))
    mx, my, mask = slice_bev_maps(R, res, 2.5, conf.slice_size, sc.hfov, sc.vfov, sc.pitch, conf.min_range_m)
    T = 2 * R + 1
    cams = []
    for i in range(sc.n):
        bev = cv2.remap(cv2.GaussianBlur(sl[i], (0, 0), 0.5), mx, my, cv2.INTER_LINEAR)
        t = np.ascontiguousarray(local_normalise(match_channels(bev, conf.channels), mask, conf.norm_sigma_m / res).transpose(1, 2, 0))
        best = (-np.inf, None)
        for h in np.arange(-window, window + 1e-9, step):
            M = cv2.getRotationMatrix2D((R, R), -(h + 360.0 * i / sc.n), 1.0)
            tr = cv2.warpAffine(t, M, (T, T))
            mr = (cv2.warpAffine(mask, M, (T, T)) > 0.5).astype(np.float32)
            r = cv2.matchTemplate(img, tr, cv2.TM_CCOEFF_NORMED, mask=np.repeat(mr[..., None], 3, 2))
            r = np.nan_to_num(r, nan=-1.0, posinf=-1.0, neginf=-1.0)
            y, x = np.unravel_index(np.argmax(r), r.shape)
            if r[y, x] > best[0]:
                best = (r[y, x], ((x + 0.5) * (res / MPP) - 0.5, (y + 0.5) * (res / MPP) - 0.5))
        cams.append(best[1])
    return np.array(cams)


def median_time(fn, items, repeats):
    per = []
    for _ in range(repeats):
        t = time.perf_counter()
        for it in items:
            fn(it)
        per.append((time.perf_counter() - t) / len(items))
    return statistics.median(per)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=8)
    ap.add_argument("--naive-queries", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--root")
    ap.add_argument("--city")
    a = ap.parse_args()
    pairs = pairs_dataset(a.root, a.city, a.queries) if a.root else pairs_flat(a.queries, a.seed)
    sc = SliceConf(n=12, size=512)
    panos = [p[0] for p in pairs]
    slicing.make_slices(panos[0], sc)  # build the cached tables once
    t_fast = median_time(lambda p: slicing.make_slices(p, sc), panos, a.repeats)
    t_naive = median_time(lambda p: naive_slices(p, sc), panos, a.repeats)
    print(f"slicing (12 x 512 px from {panos[0].shape[1]} x {panos[0].shape[0]}): "
          f"{1e3 * t_fast:.1f} ms/pano cached vs {1e3 * t_naive:.1f} ms naive -> {t_naive / t_fast:.1f}x "
          f"(one core)")
    cv2.setNumThreads(2)  # OpenCV's own remap threads; the rest of the benchmark stays on one
    t_fast2 = median_time(lambda p: slicing.make_slices(p, sc), panos, a.repeats)
    cv2.setNumThreads(1)
    # the goal is for this machine (2 cores), and OpenCV uses all cores by default in slicecli
    print(f"slicing with OpenCV on 2 threads (slicecli's default here): {1e3 * t_fast2:.1f} ms/pano "
          f"(goal <= 10 ms: {'met' if t_fast2 <= 0.010 else 'MISSED'})")
    sc256 = SliceConf(n=12, size=256)
    slicing.make_slices(panos[0], sc256)
    t256 = median_time(lambda p: slicing.make_slices(p, sc256), panos, a.repeats)
    t256n = median_time(lambda p: naive_slices(p, sc256), panos, a.repeats)
    print(f"slicing (12 x 256 px, what bev cuts): {1e3 * t256:.1f} ms/pano vs {1e3 * t256n:.1f} ms naive "
          f"-> {t256n / t256:.1f}x")

    conf = BevConf()
    est = BevEstimator(conf)
    items = [PairInput("q", "t", p, t, MPP, 2.5, 0.0, 50.0, sc) for p, t, _, _ in pairs]
    est.run(items[0], single_shot=False)
    t_bev = median_time(lambda it: est.run(it, single_shot=False), items, a.repeats)
    t_ss = median_time(lambda it: est.run(it, single_shot=True), items, 1) - t_bev
    sub = pairs[: a.naive_queries]
    t_nv = median_time(lambda p: naive_bev(p[0], p[1], conf, sc), sub, 1)
    err_fast = np.median([np.median(np.hypot(*(est.run(it, single_shot=False)[0].extra["camera"] - p[2]).T))
                          for it, p in zip(items[: a.naive_queries], sub)]) * MPP
    err_nv = np.median([np.median(np.hypot(*(naive_bev(p[0], p[1], conf, sc) - p[2]).T)) for p in sub]) * MPP
    print(f"bev (12 slices, 640-px tile, +-50 deg): {1e3 * t_bev:.0f} ms/query (+{1e3 * max(t_ss, 0):.0f} ms single-shot) "
          f"vs naive {1e3 * t_nv:.0f} ms -> {t_nv / t_bev:.1f}x (goal <= 150 ms: {'met' if t_bev <= 0.150 else 'MISSED'})")
    print(f"median slice-camera error on these pairs: bev {err_fast:.2f} m, naive {err_nv:.2f} m")


if __name__ == "__main__":
    main()
