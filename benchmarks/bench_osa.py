"""Benchmark and cross-check: naive pure-Python OSA-CVL vs the vectorised slicecli.osa.

Not a test.  Run from the repository root:

    .venv/bin/python benchmarks/bench_osa.py                 # defaults
    .venv/bin/python benchmarks/bench_osa.py --queries 10000 --baseline-queries 300 --repeats 5

Single core: the BLAS/OpenMP thread counts are pinned to 1 before numpy is
imported, and the process is pinned to one CPU where the OS allows it.

Workload (seeded, n = 12 slices): 70 % consistent configurations around a random
camera (per-slice noise on points and headings, 0-3 outlier slices, half of them
with integer pixel points as a heatmap argmax gives), 30 % random scene points
(half with random per-slice headings, half with a coherent but meaningless
heading).  The baseline runs on the first --baseline-queries of them and its
per-query time is extrapolated; the vectorised core runs on all of them.
Agreement is checked on the baseline subset.
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
           "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"):
    os.environ[_v] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, ROOT)

import osa_naive  # noqa: E402

TILE = 640.0
LG_TOL = 1e-9
XY_TOL = 1e-3
OBJ_TOL = 1e-9


def make_queries(num, n, seed):
    """Return xy (num, n, 2) and heading (num, n) float64 arrays, plus a kind label per query."""
    rng = np.random.default_rng(seed)
    xy = np.empty((num, n, 2))
    hd = np.empty((num, n))
    kinds = []
    for q in range(num):
        if rng.random() < 0.7:
            c = rng.uniform(100.0, TILE - 100.0, size=2)
            h = rng.uniform(0.0, 360.0)
            sig_p = rng.uniform(0.5, 6.0)
            sig_h = rng.uniform(0.5, 5.0)
            az = np.radians(h + 360.0 * np.arange(n) / n)
            r = rng.uniform(30.0, 200.0, size=n)
            pts = np.stack([c[0] + r * np.sin(az), c[1] - r * np.cos(az)], axis=1)
            pts += rng.normal(0.0, sig_p, size=(n, 2))
            heads = h + rng.normal(0.0, sig_h, size=n)
            m = rng.choice(4, p=[0.35, 0.3, 0.2, 0.15])
            if m:
                bad = rng.choice(n, size=m, replace=False)
                pts[bad] = rng.uniform(0.0, TILE, size=(m, 2))
                heads[bad] = h + rng.uniform(-60.0, 60.0, size=m)
            if rng.random() < 0.5:
                pts = np.round(pts)
                kinds.append("consistent-int")
            else:
                kinds.append("consistent")
        else:
            pts = rng.uniform(0.0, TILE, size=(n, 2))
            if rng.random() < 0.5:
                heads = rng.uniform(0.0, 360.0, size=n)
                kinds.append("random")
            else:
                heads = rng.uniform(0.0, 360.0) + rng.normal(0.0, 3.0, size=n)
                kinds.append("random-coherent")
        xy[q] = pts
        hd[q] = np.mod(heads, 360.0)
    return xy, hd, kinds


def _ring(c, psi, r, n):
    az = np.radians(psi + 360.0 * np.arange(n) / n)
    r = np.broadcast_to(np.asarray(r, float), (n,))
    return np.stack([c[0] + r * np.sin(az), c[1] - r * np.cos(az)], axis=1)


def edge_queries(n, seed):
    """Degenerate inputs for the agreement check only (not timed): heading wrap-around,
    integer points on exact axes (p_k == c, float-noise errors), duplicate points,
    all points equal, exact rings, the opposite-slice 45 deg boundary, no valid
    candidate, headings spread round the circle, and exact zero errors (zero handling)."""
    rng = np.random.default_rng(seed)
    cases = []

    def add(p, h, label):
        cases.append((np.asarray(p, float), np.mod(np.asarray(h, float), 360.0), label))

    for _ in range(20):
        c = rng.uniform(100, 540, 2)
        psi = rng.uniform(-8, 8)
        add(_ring(c, psi, rng.uniform(30, 200, n), n) + rng.normal(0, 2, (n, 2)),
            psi + rng.normal(0, 3, n), "wrap")
    for _ in range(40):
        c = np.round(rng.uniform(100, 540, 2))
        psi = float(rng.choice([0, 90, 180, 270, 30, 45]))
        add(np.round(_ring(c, psi, rng.choice([0, 5, 10, 20], n), n)), np.full(n, psi), "int-axis")
    for _ in range(20):
        p = rng.uniform(0, 640, (n, 2))
        k = int(rng.integers(0, n // 2))
        p[k + n // 2] = p[k]
        p[(k + 1) % n] = p[k]
        add(p, rng.uniform(0, 360, n), "duplicates")
    add(np.full((n, 2), 100.0), np.zeros(n), "all-equal")
    for psi in (0, 90, 180, 270, 30, 60):
        add(np.round(_ring((320, 320), psi, 40, n)), np.full(n, float(psi)), "exact-ring")
    if n % 2 == 0:
        for ang in (44.9, 45.0, 45.1, 30.0, 60.0):
            p = rng.uniform(200, 400, (n, 2))
            a = math.radians(ang)
            p[n // 2] = p[0] + 50 * np.array([math.sin(a), math.cos(a)])
            add(p, np.zeros(n), "opposite-boundary")
    for _ in range(10):
        c = rng.uniform(200, 440, 2)
        psi = rng.uniform(0, 360)
        add(_ring(c, psi + 180, rng.uniform(30, 100, n), n), np.full(n, psi), "no-candidate")
    for _ in range(20):
        add(rng.uniform(0, 640, (n, 2)), 360.0 * np.arange(n) / n + rng.normal(0, 1, n), "spread")
    # exact zero errors: psi_bar == 0, p_4 == p_5 == (0, 0) so that c == (0, 0) exactly,
    # and p_k = 2 u_k exactly for some k (cross product exactly 0)
    u = [(math.sin(math.radians(360.0 * k / n)), -math.cos(math.radians(360.0 * k / n)))
         for k in range(n)]
    for zeros, tiny in (((0, 1, 2, 3), None), ((0,), 1), ((0,), None), ((0, 2, 3), 1)):
        p = rng.uniform(200, 400, (n, 2))
        p[4] = p[5] = (0.0, 0.0)
        for k in zeros:
            p[k] = (2 * u[k][0], 2 * u[k][1])
        if tiny is not None:
            a = math.radians(360.0 * tiny / n + 5e-5)
            p[tiny] = (50 * math.sin(a), -50 * math.cos(a))
        add(p, np.zeros(n), "exact-zeros")
    xy = np.stack([c[0] for c in cases])
    hd = np.stack([c[1] for c in cases])
    return xy, hd, [c[2] for c in cases]


def pin_one_cpu():
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1]})
        return cpus[-1]
    except (AttributeError, OSError):
        return None


def time_median(fn, repeats):
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), times, out


def compare(base, vec, xy_list, n):
    """Per-query agreement between baseline dicts and the vectorised result object."""
    counts = {"lg_nfa": 0, "inliers": 0, "location": 0, "accepted": 0, "heading": 0}
    max_lg = 0.0
    loc = {"within_1e-3_px": 0, "farther_but_obj_not_higher": 0, "vec_obj_lower_by_>1e-6": 0}
    bad = []
    for q, b in enumerate(base):
        why = []
        lv = float(vec.lg_nfa[q])
        lb = b["lg_nfa"]
        if math.isinf(lb) or math.isinf(lv):
            if not (math.isinf(lb) and math.isinf(lv) and lb > 0 and lv > 0):
                why.append("lg_nfa")
        else:
            d = abs(lv - lb)
            max_lg = max(max_lg, d)
            if not d <= LG_TOL:
                why.append("lg_nfa")
        inl_v = [k for k in range(n) if bool(vec.inliers[q][k])]
        if inl_v != b["inliers"]:
            why.append("inliers")
        vx, vy = float(vec.xy[q][0]), float(vec.xy[q][1])
        dist = math.hypot(vx - b["xy"][0], vy - b["xy"][1])
        obj_b = obj_v = None
        if dist <= XY_TOL:
            loc["within_1e-3_px"] += 1
        else:
            if b["inliers"]:
                pts = [xy_list[q][k] for k in b["inliers"]]
                dirs = osa_naive.inlier_dirs(b["heading"], b["inliers"], n)
                obj_b = osa_naive.l1_objective(b["xy"], pts, dirs)
                obj_v = osa_naive.l1_objective((vx, vy), pts, dirs)
                if not obj_v <= obj_b + OBJ_TOL:
                    why.append("location")
                else:
                    loc["farther_but_obj_not_higher"] += 1
                    if obj_v < obj_b - 1e-6:
                        loc["vec_obj_lower_by_>1e-6"] += 1
            else:
                why.append("location")
        if bool(vec.accepted[q]) != b["accepted"]:
            why.append("accepted")
        dh = abs(float(vec.heading[q]) - b["heading"]) % 360.0
        if not min(dh, 360.0 - dh) <= 1e-9:
            why.append("heading")
        for w in why:
            counts[w] += 1
        if why:
            bad.append({"query": q, "why": why,
                        "points": [list(p) for p in xy_list[q]],
                        "baseline": {"xy": list(b["xy"]), "heading": b["heading"],
                                     "lg_nfa": lb, "inliers": b["inliers"],
                                     "accepted": b["accepted"], "best_pair": b["best_pair"],
                                     "obj": obj_b},
                        "vectorised": {"xy": [vx, vy], "heading": float(vec.heading[q]),
                                       "lg_nfa": lv, "inliers": inl_v,
                                       "accepted": bool(vec.accepted[q]), "obj": obj_v,
                                       "dist_px": dist}})
    counts["_location_detail"] = loc
    return counts, max_lg, bad


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--queries", type=int, default=10000, help="queries for the vectorised run")
    ap.add_argument("--baseline-queries", type=int, default=300,
                    help="first N queries run (and checked) with the naive baseline")
    ap.add_argument("--repeats", type=int, default=5, help="timing repeats (median reported)")
    ap.add_argument("--baseline-repeats", type=int, default=None,
                    help="timing repeats for the baseline (default: --repeats)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n", type=int, default=12, help="slices per query")
    ap.add_argument("--dump", default=None, help="write disagreeing queries to this JSON file")
    ap.add_argument("--show", type=int, default=3, help="print this many disagreements")
    ap.add_argument("--no-edge", action="store_true",
                    help="skip the extra degenerate inputs in the agreement check")
    ap.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    args = ap.parse_args(argv)
    nb = min(args.baseline_queries, args.queries)
    brep = args.baseline_repeats or args.repeats

    cpu = None if args.no_pin else pin_one_cpu()
    print(f"single core: threads=1, pinned to cpu {cpu}" if cpu is not None
          else "single core: threads=1 (not pinned)")

    xy, hd, kinds = make_queries(args.queries, args.n, args.seed)
    mix = {k: kinds.count(k) for k in sorted(set(kinds))}
    print(f"queries: {args.queries} (n={args.n}, seed={args.seed}); mix {mix}")

    xy_list = xy[:nb].tolist()
    hd_list = hd[:nb].tolist()
    qfun = osa_naive.make_q()
    osa_naive.estimate_one(xy_list[0], hd_list[0], q=qfun)  # warm-up: scipy import, not timed
    t_base, tb_all, base = time_median(
        lambda: osa_naive.estimate_batch(xy_list, hd_list, q=qfun), brep)
    base_ms = 1e3 * t_base / nb
    print(f"baseline  : {nb} queries x {brep} runs, median {t_base:.3f} s "
          f"-> {base_ms:.3f} ms/query, {nb / t_base:.1f} queries/s "
          f"(runs: {', '.join(f'{t:.3f}' for t in tb_all)})")
    t_search, _, _ = time_median(
        lambda: osa_naive.estimate_batch(xy_list, hd_list, q=qfun, refine=False), brep)
    print(f"baseline  : of which pair search + scoring {1e3 * t_search / nb:.3f} ms/query, "
          f"L-BFGS-B refinement {1e3 * (t_base - t_search) / nb:.3f} ms/query")
    n_acc = sum(b["accepted"] for b in base)
    n_inf = sum(math.isinf(b["lg_nfa"]) for b in base)
    print(f"baseline  : accepted {n_acc}/{nb}, no valid candidate {n_inf}/{nb}")

    try:
        from slicecli import osa
    except ImportError as exc:
        print(f"vectorised: slicecli.osa not available ({exc}); baseline only.")
        return 0

    t0 = time.perf_counter()
    osa.estimate(xy, hd)  # cold call (imports, caches, any JIT), not in the median
    t_cold = time.perf_counter() - t0
    t_vec, tv_all, vec_all = time_median(lambda: osa.estimate(xy, hd), args.repeats)
    vec_qps = args.queries / t_vec
    base_qps = nb / t_base
    print(f"vectorised: {args.queries} queries x {args.repeats} runs, median {t_vec:.3f} s "
          f"-> {vec_qps:.0f} queries/s, {1e6 * t_vec / args.queries:.2f} us/query "
          f"(runs: {', '.join(f'{t:.3f}' for t in tv_all)}; cold first call {t_cold:.3f} s)")
    ratio = vec_qps / base_qps
    print(f"speed-up  : {ratio:.0f}x (goal >= 300x) -> {'OK' if ratio >= 300 else 'BELOW GOAL'}; "
          f"vs the baseline's search stage alone {vec_qps * t_search / nb:.0f}x")

    # Agreement: the vectorised result on the baseline subset, taken from the full run.
    class _Sub:
        pass

    sub = _Sub()
    for name in ("xy", "heading", "lg_nfa", "inliers", "accepted"):
        setattr(sub, name, np.asarray(getattr(vec_all, name))[:nb])
    counts, max_lg, bad = compare(base, sub, xy_list, args.n)
    print(f"agreement on {nb} queries: {len(bad)} disagreeing; by field {counts}; "
          f"max |d lg_nfa| (finite) {max_lg:.3g}")
    for d in bad[:args.show]:
        print(json.dumps({"query": d["query"], "kind": kinds[d["query"]], "why": d["why"],
                          "points": d["points"], "headings": hd_list[d["query"]],
                          "baseline": d["baseline"], "vectorised": d["vectorised"]}))
    if not args.no_edge:
        exy, ehd, ekinds = edge_queries(args.n, args.seed)
        ebase = osa_naive.estimate_batch(exy.tolist(), ehd.tolist(), q=qfun)
        evec = osa.estimate(exy, ehd)
        ecounts, emax, ebad = compare(ebase, evec, exy.tolist(), args.n)
        print(f"agreement on {len(ebase)} degenerate inputs: {len(ebad)} disagreeing; "
              f"by field {ecounts}; max |d lg_nfa| (finite) {emax:.3g}")
        for d in ebad[:args.show]:
            print(json.dumps({"edge_case": d["query"], "kind": ekinds[d["query"]], "why": d["why"],
                              "points": d["points"], "headings": ehd[d["query"]].tolist(),
                              "baseline": d["baseline"], "vectorised": d["vectorised"]}))
        for d in ebad:
            d["kind"] = "edge:" + ekinds[d["query"]]
            d["headings"] = ehd[d["query"]].tolist()
        bad = bad + ebad
    if args.dump:
        for d in bad:
            if "headings" in d:
                continue
            d["headings"] = hd_list[d["query"]]
            d["kind"] = kinds[d["query"]]
        with open(args.dump, "w") as f:
            json.dump(bad, f, indent=1)
        print(f"disagreements written to {args.dump}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
