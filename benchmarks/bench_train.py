"""Benchmark (not a test): training throughput of ``slicecli train slice`` in samples (panoramas)
per second, one process against two gloo ranks (torchrun), and 0 against 2 DataLoader workers.

    .venv/bin/python benchmarks/bench_train.py [--repeats 3] [--epochs 3] [--limit 8] [--batch 4]
                                               [--config tiny] [--root R --city C] [--only ddp|workers]

Each variant is a fresh ``python -m slicecli train slice`` (``--val-split none``) on the same
panoramas; its rate is the panoramas of epochs 2.. over their seconds (the checkpoint's per-epoch
``seconds``: the first epoch, with start-up and first-touch costs, is left out). Variants run
interleaved, ``--repeats`` times, and the median is reported, so a load shared with other jobs
hits all of them alike. Variants:

* ddp: 1 process with 2 torch threads (the machine's cores), 1 process with 1 thread, and
  ``torch.distributed.run --nproc_per_node 2`` (gloo, 1 thread per rank: torchrun's default);
* workers: 1 process (1 thread) with ``--workers 0`` and ``--workers 2``.
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def run(args, out, threads, launcher=()):
    import torch

    env = {**os.environ, "PYTHONPATH": str(HERE), "OMP_NUM_THREADS": str(threads)}
    cmd = [sys.executable, *launcher, "-m", "slicecli", "train", "slice", *args, "--out", str(out), "--threads",
           str(threads), "--no-progress", "--val-split", "none"]
    p = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if p.returncode:
        sys.exit(f"failed: {' '.join(cmd)}\n{p.stderr[-2000:]}")
    hist = torch.load(out, weights_only=True)["metrics"]["history"]
    return sum(h["seconds"] for h in hist[1:])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(HERE / "sample_data" / "vigor_synth"))
    ap.add_argument("--city", default="SynthA")
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--limit", type=int, default=8, help="training panoramas")
    ap.add_argument("--batch", type=int, default=4, help="global batch (panoramas per step)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", choices=["ddp", "workers"], default=None)
    a = ap.parse_args()
    base = ["--root", a.root, "--city", a.city, "--config", a.config, "--epochs", str(a.epochs), "--set",
            f"limit={a.limit}", "--set", f"batch_panos={a.batch}"]
    torchrun = ("-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2")
    variants = {}
    if a.only in (None, "ddp"):
        variants.update({"1 process, 2 threads": (base, 2, ()), "1 process, 1 thread": (base, 1, ()),
                         "2 gloo ranks (torchrun), 1 thread each": (base, 1, torchrun)})
    if a.only in (None, "workers"):
        variants.update({"1 process, --workers 0": (base + ["--workers", "0"], 1, ()),
                         "1 process, --workers 2": (base + ["--workers", "2"], 1, ())})
    secs = {k: [] for k in variants}
    n = a.limit * (a.epochs - 1)
    with tempfile.TemporaryDirectory(prefix="bench-train-") as tmp:
        for r in range(a.repeats):
            for i, (name, (args, threads, launcher)) in enumerate(variants.items()):
                secs[name].append(run(args, Path(tmp) / f"w{i}.pt", threads, launcher))
                print(f"repeat {r + 1}: {name}: {n / secs[name][-1]:.2f} panoramas/s", file=sys.stderr)
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "?")
    print(f"{cpu}, {os.cpu_count()} cores; config {a.config}, {a.limit} panoramas x {a.epochs - 1} timed epochs, "
          f"global batch {a.batch}, median of {a.repeats}")
    print("| variant | panoramas/s | s per timed epochs |\n|---|---|---|")
    for name, s in secs.items():
        m = statistics.median(s)
        print(f"| {name} | {n / m:.2f} | {m:.2f} |")


if __name__ == "__main__":
    main()
