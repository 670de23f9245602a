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
* workers: 1 process (1 thread) with ``--workers 0`` and ``--workers 2``;
* loader: the data pipeline alone (what keeps a GPU fed): the panoramas per second that
  :func:`slicecli.learned.trainer.prepared_steps` delivers with 0 and 2 workers, for the tiny
  config's samples and for Slice-Loc's (512-px slices and tiles), no training.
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


def loader(a):
    """Panoramas/s of the step preparation alone, 0 vs 2 workers, interleaved, median of repeats."""
    import time

    import torch

    from slicecli.learned.ccvpe.model import make_conf
    from slicecli.learned.ccvpe.train import CCVPEFamily, CCVPETrainConf
    from slicecli.learned.records import training_records
    from slicecli.learned.sliceloc.train import SliceLocFamily, SliceLocTrainConf
    from slicecli.learned.trainer import prepared_steps

    torch.set_num_threads(1)
    fams = {"tiny": CCVPEFamily(make_conf("tiny", {}), CCVPETrainConf(limit=a.limit, batch_panos=a.batch)),
            "slice-loc": SliceLocFamily(SliceLocTrainConf(limit=a.limit, batch_panos=a.batch))}
    recs, _ = training_records(a.root, [a.city], "same_area_train", "none", a.limit, None)
    rates = {(f, w): [] for f in fams for w in (0, 2)}
    cpu = {k: [] for k in rates}
    n = len(recs) * a.epochs
    for _ in range(a.repeats):
        for (f, w) in rates:
            t0, c0 = time.perf_counter(), time.process_time()
            for e in range(a.epochs):
                for _s in prepared_steps(fams[f], recs, fams[f].epoch_steps(recs, e), w):
                    pass
            rates[(f, w)].append(n / (time.perf_counter() - t0))
            cpu[(f, w)].append(1e3 * (time.process_time() - c0) / n)
    print(f"loader alone: {len(recs)} panoramas x {a.epochs} epochs, batch {a.batch}, median of {a.repeats}; "
          "CPU: the training process's own CPU time per panorama (what the workers take off it)")
    print("| samples of | --workers 0 | --workers 2 |\n|---|---|---|")
    for f in fams:
        print(" | ".join([f"| {f}"] + [f"{statistics.median(rates[(f, w)]):.2f} panoramas/s, CPU "
                                        f"{statistics.median(cpu[(f, w)]):.0f} ms" for w in (0, 2)]) + " |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", default=str(HERE / "sample_data" / "vigor_synth"))
    ap.add_argument("--city", default="SynthA")
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--limit", type=int, default=8, help="training panoramas")
    ap.add_argument("--batch", type=int, default=4, help="global batch (panoramas per step)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", choices=["ddp", "workers", "loader"], default=None)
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
    if a.only in (None, "loader"):
        loader(a)
    secs = {k: [] for k in variants}
    if not variants:
        return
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
