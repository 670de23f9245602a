"""Benchmark: chunked streaming retrieval vs the naive full similarity matrix, in the same run.

Not a test. Run from the repository root:

    .venv/bin/python benchmarks/bench_retrieval.py                       # defaults
    .venv/bin/python benchmarks/bench_retrieval.py --queries 20000 --tiles 40000 --dim 512

Both methods produce what ``slicecli retrieve`` needs: the top-k tiles per query (scores, ids)
and the exact rank of the positive (tiles scoring strictly above it) for R@k / hit rate.

* chunked: FAISS ``IndexFlatIP`` search and the positive ranks, ``--chunk`` queries at a time
  (``slicecli.retrieval.index.search_chunked`` + ``metrics.positive_ranks``): memory
  O(queries x k + chunk x tiles);
* naive: the whole (queries x tiles) float32 similarity matrix, ``argpartition`` for the top-k
  and ``(S > s_pos).sum(1)`` for the ranks (what a straightforward script does).

Encoding throughput (``--encode``): panoramas/s and tiles/s of the training-free ``polar``
encoder and of learned checkpoints (``--weights``, repeatable) on the same files in the same run
(decode + resize + network, as ``slicecli retrieve`` encodes), the median of ``--repeats`` runs,
and each encoder's ratio against ``polar``:

    .venv/bin/python benchmarks/bench_retrieval.py --encode --root sample_data/vigor_synth --city SynthA \
        --weights sample_data/models/retrieval_polar_tiny.pt --weights sample_data/models/retrieval_tiny.pt

Each method runs in a fresh subprocess (so peak RSS is its own); peak memory = peak RSS minus
the RSS after the embeddings were made. Thread counts are pinned (``--threads``, default 1)
for both. The results are checked to agree (top-1 ids and ranks).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def _rss_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _peak_mb() -> float:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def worker(args):
    import time

    import numpy as np

    sys.path.insert(0, ROOT)
    import faiss

    faiss.omp_set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    t = rng.normal(size=(args.tiles, args.dim)).astype(np.float32)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    pos = rng.integers(0, args.tiles, args.queries)
    q = t[pos] + 2.2 * rng.normal(size=(args.queries, args.dim)).astype(np.float32) / np.sqrt(args.dim)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q = q.astype(np.float32)
    base = _rss_mb()
    # reset the high-water mark where the kernel allows it (Linux: write 5 to clear_refs)
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass
    t0 = time.perf_counter()
    if args.method == "chunked":
        from slicecli.retrieval.index import build_index, search_chunked
        from slicecli.retrieval.metrics import positive_ranks

        index = build_index(t, "flat")
        _, ids = search_chunked(index, q, args.k, chunk=args.chunk)
        rank, _ = positive_ranks(q, t, pos, chunk=args.chunk)
    else:
        s = q @ t.T
        part = np.argpartition(-s, args.k - 1, axis=1)[:, :args.k]
        ps = np.take_along_axis(s, part, axis=1)
        ids = np.take_along_axis(part, np.argsort(-ps, axis=1, kind="stable"), axis=1)
        gt = s[np.arange(len(q)), pos]
        rank = (s > gt[:, None]).sum(axis=1)
        del s
    dt = time.perf_counter() - t0
    peak = _peak_mb()
    np.save(args.result, np.concatenate([ids[:, :1].astype(np.int64), rank[:, None].astype(np.int64)], axis=1))
    print(json.dumps({"method": args.method, "seconds": dt, "peak_mb": peak - base, "base_mb": base,
                      "r1": float(np.mean(rank == 0))}))


def encode_bench(args) -> int:
    """Panoramas/s and tiles/s of polar and of each --weights checkpoint, same files, medians."""
    import statistics
    import time
    from pathlib import Path

    sys.path.insert(0, ROOT)
    from slicecli.retrieval.encoders import EncoderContext, make_encoder

    root = Path(args.root)
    panos = sorted((root / args.city / "panorama").glob("*.jpg"))[:args.n]
    tiles = sorted((root / args.city / "satellite").glob("*.png"))[:args.n]
    if not panos or not tiles:
        print(f"no panoramas / tiles under {root / args.city}")
        return 1
    ctx = EncoderContext()
    meta = root / args.city / "meta.json"
    if meta.exists():
        m = json.loads(meta.read_text())
        ctx = EncoderContext(int(m.get("tile_size", 640)), float(m.get("meters_per_pixel", 0.111262)),
                             float(m.get("camera_height_m", 2.5)))
    encs = [("polar", make_encoder("polar", context=ctx, progress=False))]
    for w in args.weights:
        encs.append((f"learned:{Path(w).name}", make_encoder("learned", weights=w, progress=False,
                                                             options={"threads": args.threads})))
    print(f"encoding {len(panos)} panoramas and {len(tiles)} tiles of {root / args.city}, {args.threads} thread(s), "
          f"median of {args.repeats} runs")
    res = {}
    for name, enc in encs:
        tq, tt = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            enc.encode_queries(panos)
            tq.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            enc.encode_tiles(tiles)
            tt.append(time.perf_counter() - t0)
        res[name] = (len(panos) / statistics.median(tq), len(tiles) / statistics.median(tt))
    p0, t0 = res["polar"]
    for name, (pq, pt) in res.items():
        print(f"  {name:40s} {pq:8.1f} panoramas/s ({pq / p0:5.2f}x polar)   {pt:8.1f} tiles/s ({pt / t0:5.2f}x polar)")
    return 0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--encode", action="store_true", help="encoding throughput of polar vs --weights instead")
    ap.add_argument("--root", default=os.path.join(ROOT, "sample_data", "vigor_synth"))
    ap.add_argument("--city", default="SynthA")
    ap.add_argument("--weights", action="append", default=[])
    ap.add_argument("--n", type=int, default=200, help="--encode: at most this many panoramas and tiles")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--queries", type=int, default=10000)
    ap.add_argument("--tiles", type=int, default=20000)
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--k", type=int, default=10)
    ap.add_argument("--chunk", type=int, default=1024)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--method", choices=["chunked", "naive"], help=argparse.SUPPRESS)
    ap.add_argument("--result", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.method:
        return worker(args)
    if args.encode:
        import torch

        torch.set_num_threads(args.threads)
        return encode_bench(args)

    import tempfile

    import numpy as np

    env = dict(os.environ)
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        env[v] = str(args.threads)
    full_mb = args.queries * args.tiles * 4 / 2**20
    print(f"{args.queries} queries x {args.tiles} tiles, dim {args.dim}, k {args.k}, chunk {args.chunk}, "
          f"{args.threads} thread(s); the full similarity matrix would be {full_mb:.0f} MiB")
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for method in ("chunked", "naive"):
            out = os.path.join(tmp, method + ".npy")
            cmd = [sys.executable, os.path.abspath(__file__), "--method", method, "--result", out]
            for k in ("queries", "tiles", "dim", "k", "chunk", "threads", "seed"):
                cmd += [f"--{k}", str(getattr(args, k))]
            p = subprocess.run(cmd, env=env, capture_output=True, text=True)
            if p.returncode != 0:
                print(f"{method} failed (exit {p.returncode}):\n{p.stderr[-2000:]}")
                return 1
            res[method] = json.loads(p.stdout.strip().splitlines()[-1])
            res[method]["out"] = np.load(out)
            print(f"  {method:8s} {res[method]['seconds']:8.2f} s   peak +{res[method]['peak_mb']:8.1f} MiB"
                  f"   (R@1 {100 * res[method]['r1']:.2f} %)")
        a, b = res["chunked"]["out"], res["naive"]["out"]
        same_rank = bool(np.array_equal(a[:, 1], b[:, 1]))
        same_top1 = float(np.mean(a[:, 0] == b[:, 0]))
    c, n = res["chunked"], res["naive"]
    print(f"ratio naive/chunked: time {n['seconds'] / c['seconds']:.2f}x, "
          f"peak memory {n['peak_mb'] / max(c['peak_mb'], 1e-3):.1f}x")
    print(f"agreement: positive ranks identical: {same_rank}; top-1 ids identical for {100 * same_top1:.2f} % "
          "(differences only on exact score ties)")
    return 0 if same_rank else 1


if __name__ == "__main__":
    sys.exit(main())
