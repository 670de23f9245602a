"""Benchmark (not a test): ``localize`` over the top 5 and the top 20 of the same queries, this
checkout against a baseline checkout, interleaved in one run (issue 34's goals).

    .venv/bin/python benchmarks/bench_topk.py --root DATA --city SynthC --retrieval RET20.csv \
        --baseline /tmp/base12e0cca [--queries 40] [--ks 5,20] [--repeats 3] [--workers 2] \
        [--estimator bev-net] [--weights sample_data/models/bev_net.pt] [--out DIR]

Each run is ``python -m slicecli localize --retrieval RET --topk K --workers W`` in a fresh
process (start-up, image decoding, the depth truth, OSA-CVL and the outputs included), with
``--estimator-set threads=1`` for bev-net (one torch thread per worker process, as the
synthetic-city recipe runs it), rotation noise 45 deg, seed 0. The baseline runs with its
checkout first on ``PYTHONPATH`` (from a folder outside this one, so neither checkout shadows
the other), e.g. ``git worktree add /tmp/base12e0cca 12e0cca``. Order per repeat: for each K,
baseline then this (ABAB...). Prints the median wall per run and per query, the speed-up per
K, the top-20 / top-5 cost per query, and how the two checkouts' rows agree: accept decisions
(LOC.csv ``accepted``), the camera estimate's distance (px) and every slice's scene point
(LOC.poses.csv ``x, y``). On a shared machine only the ratios of one run mean anything.
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def cpu_name() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def subset(ret, queries, out) -> int:
    """The rows of the first ``queries`` queries of RET (file order) -> ``out``; their count."""
    with open(ret, newline="") as f:
        rows = list(csv.reader(f))
    head, body = rows[0], rows[1:]
    qi = head.index("query_id")
    keep = list(dict.fromkeys(r[qi] for r in body))[:queries]
    keep_set = set(keep)
    with open(out, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(head)
        w.writerows(r for r in body if r[qi] in keep_set)
    return len(keep)


def localize(checkout, args, ret, k, out) -> float:
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    est = ["--estimator", args.estimator]
    if args.estimator == "bev-net":
        est += ["--estimator-set", f"weights={Path(args.weights).resolve()}", "--estimator-set", "threads=1"]
    cmd = [sys.executable, "-m", "slicecli", "localize", "--root", str(Path(args.root).resolve()), "--city",
           args.city, "--split", args.split, "--retrieval", str(ret), "--topk", str(k), *est, "--workers",
           str(args.workers), "--rotation-noise", "45", "--seed", "0", "--out", str(out), "--no-progress"]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, env=env, cwd=tempfile.gettempdir(), capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if p.returncode:
        sys.exit(f"{checkout}: localize failed:\n{p.stderr[-2000:]}")
    return dt


def rows(path, key=("query_id", "ref_id")):
    with open(path, newline="") as f:
        return {tuple(r[c] for c in key): r for r in csv.DictReader(f)}


def agreement(base_loc, new_loc) -> str:
    a, b = rows(base_loc), rows(new_loc)
    common = sorted(set(a) & set(b))
    same = sum(a[k]["accepted"] == b[k]["accepted"] for k in common)
    d = sorted(((float(a[k]["x"]) - float(b[k]["x"])) ** 2 + (float(a[k]["y"]) - float(b[k]["y"])) ** 2) ** 0.5
               for k in common)
    pa = rows(str(base_loc)[:-4] + ".poses.csv", ("query_id", "ref_id", "slice"))
    pb = rows(str(new_loc)[:-4] + ".poses.csv", ("query_id", "ref_id", "slice"))
    ps = sorted(((float(pa[k]["x"]) - float(pb[k]["x"])) ** 2 + (float(pa[k]["y"]) - float(pb[k]["y"])) ** 2) ** 0.5
                for k in set(pa) & set(pb))
    within = sum(v <= 0.5 for v in ps)
    return (f"{len(common)} pairs ({len(a)} / {len(b)} rows): same accept decision {same} "
            f"({100.0 * same / max(1, len(common)):.2f} %); camera estimate moved max {d[-1]:.3g} px, "
            f"{sum(v <= 0.5 for v in d)} within 0.5 px; slice scene points {within} of {len(ps)} within 0.5 px "
            f"(max {ps[-1]:.3g} px, identical {sum(v == 0 for v in ps)})")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", required=True)
    ap.add_argument("--city", required=True)
    ap.add_argument("--split", default="same_area_test")
    ap.add_argument("--retrieval", required=True, help="a RET.csv with at least max(--ks) candidates per query")
    ap.add_argument("--baseline", required=True, help="the baseline checkout (its root folder)")
    ap.add_argument("--queries", type=int, default=40)
    ap.add_argument("--ks", default="5,20")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--estimator", default="bev-net")
    ap.add_argument("--weights", default=str(REPO / "sample_data" / "models" / "bev_net.pt"))
    ap.add_argument("--out", default=None, help="folder for the runs' outputs (default: a temporary one)")
    a = ap.parse_args()
    ks = [int(k) for k in a.ks.split(",")]
    out = Path(a.out or tempfile.mkdtemp(prefix="bench_topk_"))
    out.mkdir(parents=True, exist_ok=True)
    ret = out / "RET.csv"
    nq = subset(a.retrieval, a.queries, ret)
    print(f"{cpu_name()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at the start; "
          f"{nq} queries, {a.estimator}, {a.workers} workers, {a.repeats} repeats, outputs in {out}")
    variants = {"baseline": Path(a.baseline).resolve(), "this": REPO}
    wall = {(v, k): [] for v in variants for k in ks}
    for r in range(a.repeats):
        for k in ks:
            for v, checkout in variants.items():
                dt = localize(checkout, a, ret, k, out / f"{v}-k{k}-r{r}" / "LOC.csv")
                wall[(v, k)].append(dt)
                print(f"  repeat {r} top-{k} {v}: {dt:.1f} s", flush=True)
    med = {key: statistics.median(v) for key, v in wall.items()}
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    print("| K | baseline s (per query) | this s (per query) | speed-up |")
    print("|---|---|---|---|")
    for k in ks:
        b, t = med[("baseline", k)], med[("this", k)]
        print(f"| {k} | {b:.1f} ({b / nq:.3f}) | {t:.1f} ({t / nq:.3f}) | {b / t:.2f}x |")
    if len(ks) > 1:
        lo, hi = min(ks), max(ks)
        for v in variants:
            print(f"{v}: top-{hi} / top-{lo} per query {med[(v, hi)] / med[(v, lo)]:.2f}x")
    for k in ks:
        print(f"top-{k} rows, baseline vs this (repeat 0): "
              f"{agreement(out / f'baseline-k{k}-r0' / 'LOC.csv', out / f'this-k{k}-r0' / 'LOC.csv')}")


if __name__ == "__main__":
    main()
