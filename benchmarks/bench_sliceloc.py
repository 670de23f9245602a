"""Benchmark (not a test): the Slice-Loc forward, batched (ours) vs its literal loop form.

Run from the repository root (torch and efficientnet-pytorch needed):

    .venv/bin/python benchmarks/bench_sliceloc.py                 # one pair = 12 slices, CPU
    .venv/bin/python benchmarks/bench_sliceloc.py --device cuda --pairs 4

Both forms use the same randomly initialised :class:`SliceLocNet` weights (speed does not
depend on them) on the same random ImageNet-normalised inputs, same threads. The baseline is
the computation as the public model writes it: ``benchmarks/sliceloc_loop.py`` (the aerial cells
one at a time and, per matching level, the aerial map rolled 16 times) on a copy of the net in
the public layout (NCHW tensors, the package's two-op swish). A second line isolates the
batched matching: the loop form on our layout (channels-last, fused SiLU). All must agree
(checked: heatmap and orientation field within float32 rounding). Then ``localize --estimator slice-loc``
seconds per pair on the sample (a random-init checkpoint), the whole pipeline: slicing, PIL
tile preparation, forward, read-out, conversion. Medians over ``--repeats``.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import torch  # noqa: E402

from sliceloc_loop import loop_forward  # noqa: E402
from slicecli.learned.sliceloc.model import SliceLocNet  # noqa: E402


def timed(fn, repeats):
    fn()  # warm up (allocator, kernel selection)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=1, help="pairs per forward pass (x --slices)")
    ap.add_argument("--slices", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--skip-localize", action="store_true")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    net = SliceLocNet().eval().to(a.device)
    B = a.pairs * a.slices
    g = torch.Generator().manual_seed(1)
    grd = torch.randn(B, 3, 512, 512, generator=g).to(a.device)
    sat = torch.randn(B, 3, 512, 512, generator=g).to(a.device)
    sync = torch.cuda.synchronize if a.device.startswith("cuda") else (lambda: None)

    def ours():
        with torch.inference_mode():
            out = net(grd, sat)
        sync()
        return out

    public = copy.deepcopy(net).to(memory_format=torch.contiguous_format)
    for enc in (public.grd_efficientnet, public.sat_efficientnet):
        enc.set_swish(memory_efficient=True)  # the package's default swish, as the public code runs
    grd_c, sat_c = grd.contiguous(), sat.contiguous()

    def loop(model=public, x=grd_c, y=sat_c):
        with torch.inference_mode():
            out = loop_forward(model, x, y)
        sync()
        return out

    o = ours()
    for label, r in (("public layout", loop()), ("our layout", loop(net, grd, sat))):
        for i, name in ((1, "heatmap"), (2, "orientation")):
            d = (o[i] - r[i]).abs().max().item() / max(r[i].abs().max().item(), 1e-30)
            print(f"agreement {name} ({label}): max |ours - loop| / max |loop| = {d:.2e}")
            assert d < 1e-5, f"{name} disagrees"
    t_ours, t_loop = timed(ours, a.repeats), timed(loop, a.repeats)
    t_loop_ours = timed(lambda: loop(net, grd, sat), a.repeats)
    head = f"forward, {B} slices ({a.pairs} pair(s)) on {a.device}, {torch.get_num_threads()} threads"
    print(f"{head}: ours {t_ours:.2f} s, literal loop form {t_loop:.2f} s  ->  {t_loop / t_ours:.2f}x")
    print(f"{head}: ours {t_ours:.2f} s, loop form on our layout {t_loop_ours:.2f} s  ->  {t_loop_ours / t_ours:.2f}x "
          "(the batched matching and cells alone)")
    if a.skip_localize:
        return
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        w = Path(tmp) / "model.pt"
        torch.save({"module." + k: v.cpu() for k, v in net.state_dict().items()}, w)
        cmd = [sys.executable, "-m", "slicecli.cli", "localize", "--root", str(ROOT / "sample_data/vigor_synth"),
               "--city", "SynthA", "--estimator", "slice-loc", "--estimator-set", f"weights={w}",
               "--estimator-set", f"device={a.device}", "--limit", "3", "--no-progress", "--out", str(Path(tmp) / "LOC.csv")]
        t = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True, text=True)
        wall = time.perf_counter() - t
        import json

        per = json.loads((Path(tmp) / "LOC.meta.json").read_text())["summary"]["seconds_per_pair_median"]
        print(f"localize --estimator slice-loc on the sample (3 pairs, {a.device}): median {per:.2f} s per pair "
              f"({wall:.1f} s wall incl. start-up and model load)")


if __name__ == "__main__":
    main()
