"""Benchmark (not a test): the Slice-Loc forward, fp32 eager vs each inference mode, same run.

Run from the repository root (torch and efficientnet-pytorch needed):

    .venv/bin/python benchmarks/bench_sliceloc.py --weights W.pt --threads 1 \\
        --dress /tmp/DRESS SynthD                      # + agreement on a synthetic DReSS-D city
    .venv/bin/python benchmarks/bench_sliceloc.py --loop # + the batched forward vs its loop form

1. **Forward** of ``--pairs`` x ``--slices`` slices (random ImageNet-scale inputs, ``--weights``
   or seeded random weights; speed does not depend on them), fp32, ``torch.inference_mode``:
   ``eager`` (the public forward as :class:`SliceLocNet` writes it, then the read-out: the
   baseline), ``crop`` (:meth:`SliceLocNet.locate` on the same net: the orientation decoder on
   the peak's receptive field only), ``fast`` (``locate`` on :func:`inference_copy`: batch norms
   folded, SE convs as matrix products; what ``--estimator-set mode=fast`` runs), ``onnx``
   (``fast``'s locate exported to ONNX and run by ONNX Runtime, ``mode=onnx``; the export and
   session times are printed; skipped with its reason without onnxruntime). Interleaved
   (eager, crop, fast, onnx, eager, ...), one warm-up each, medians over ``--repeats``; each mode's
   read-out is compared with eager's (argmax px, orientation deg). ``bf16`` is timed where the
   CPU has bf16 units, else its refusal line is printed.
2. **localize --estimator slice-loc** once per mode (``mode=eager``, ``fast``, ``onnx``; the
   sample's SynthA and, with ``--dress``, a DReSS-D city) on ``--agree-pairs`` pairs: seconds
   per pair (LOC.meta.json medians) and each mode's agreement with eager: per slice the position
   (tile px) and heading (deg), per pair the accept decision and lg NFA.
3. ``--loop``: the batched forward against ``benchmarks/sliceloc_loop.py``, the computation as
   the public model writes it (aerial cells one at a time, the aerial map rolled 16 times per
   level) on a copy in the public layout (NCHW, the package's two-op swish).

Timings are ratios within one run: on a shared machine absolute seconds move with the load.
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.learned.runtime import check_bf16  # noqa: E402
from slicecli.learned.sliceloc.model import SliceLocNet, inference_copy, load_sliceloc, read_out, read_out_at  # noqa: E402


def timed(fn, repeats):
    fn()  # warm up (allocator, kernel selection)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def interleaved(fns: dict, repeats: int) -> dict:
    """Median seconds of each fn, the runs interleaved (the caller has run each once: warm-up)."""
    ts = {k: [] for k in fns}
    for _ in range(repeats):
        for k, f in fns.items():
            t = time.perf_counter()
            f()
            ts[k].append(time.perf_counter() - t)
    return {k: statistics.median(v) for k, v in ts.items()}


def read_out_gap(a, b):
    """(max argmax distance px, max orientation difference deg) between two (B, 4) read-outs."""
    d = np.hypot(*(a[:, :2] - b[:, :2]).T).max()
    ang = np.degrees(np.abs(np.angle((a[:, 2] + 1j * a[:, 3]) / (b[:, 2] + 1j * b[:, 3])))).max()
    return float(d), float(ang)


def onnx_locator(weights, tmp, threads):
    """mode=onnx's runner for ``weights`` (exported into ``tmp``), the export and session
    seconds; None and the reason without onnxruntime."""
    from slicecli.learned import onnxrt
    from slicecli.learned.sliceloc.estimator import ONNX_GRAPH, OnnxLocator
    from slicecli.learned.sliceloc.model import LocateGraph

    try:
        onnxrt.require("bench onnx")
    except SlicecliError as e:
        return None, str(e)
    path = onnxrt.export_path(weights, ONNX_GRAPH, tmp)
    graph = LocateGraph(inference_copy(load_sliceloc(weights, device="cpu")))
    t = time.perf_counter()
    onnxrt.cached_export(path, graph, graph.example(), graph.inputs, graph.outputs, graph.dynamic_axes)
    t_export = time.perf_counter() - t
    t = time.perf_counter()
    loc = OnnxLocator(onnxrt.OrtGraph(path, threads))
    return loc, f"export {t_export:.1f} s, session {time.perf_counter() - t:.1f} s ({path.stat().st_size / 1e6:.0f} MB)"


def forward_modes(net, a, weights, tmp):
    B = a.pairs * a.slices
    g = torch.Generator().manual_seed(1)
    grd, sat = torch.randn(B, 3, 512, 512, generator=g), torch.randn(B, 3, 512, 512, generator=g)
    fast = inference_copy(net)

    def eager():
        _, heat, ori = net(grd, sat)[:3]
        return read_out(heat, ori)

    def crop():
        _, r, c, o = net.locate(grd, sat)
        return read_out_at(r, c, o)

    def fast_():
        _, r, c, o = fast.locate(grd, sat)
        return read_out_at(r, c, o)

    fns = {"eager": eager, "crop": crop, "fast": fast_}
    onnx, why = onnx_locator(weights, tmp, a.threads) if "onnx" in a.modes else (None, "not asked for")
    print(f"onnx: {why}")
    if onnx is not None:
        def onnx_():
            _, r, c, o = onnx.locate(grd, sat)
            return read_out_at(r, c, o)
        fns["onnx"] = onnx_
    try:
        check_bf16("cpu", "bench")

        def bf16():
            with torch.autocast("cpu", dtype=torch.bfloat16):
                return fast_()
        fns["bf16"] = bf16
    except SlicecliError as e:
        print(f"bf16: not timed: {e}")
    fns = {k: f for k, f in fns.items() if k == "eager" or k in a.modes}
    with torch.inference_mode():
        ref = eager()
        for k, f in fns.items():
            px, deg = read_out_gap(f(), ref)
            print(f"agreement {k} vs eager ({B} slices): argmax max {px:.3g} px, orientation max {deg:.3g} deg")
        t = interleaved(fns, a.repeats)
    head = f"forward, {B} slices ({a.pairs} pair(s)), cpu, {torch.get_num_threads()} thread(s), median of {a.repeats}"
    for k, v in t.items():
        print(f"{head}: {k} {v:.2f} s  ({t['eager'] / v:.2f}x eager)")


def localize_runs(weights, root, city, a, tmp):
    """localize once per mode (eager, fast, onnx) -> each mode's agreement with eager and
    seconds per pair."""
    import pandas as pd

    out = {}
    modes = ["eager", "fast"] + (["onnx"] if importlib.util.find_spec("onnxruntime") else [])
    for mode in modes:
        d = Path(tmp) / f"{city}-{mode}"
        d.mkdir()
        cmd = [sys.executable, "-m", "slicecli.cli", "localize", "--root", str(root), "--city", city,
               "--estimator", "slice-loc", "--estimator-set", f"weights={weights}", "--estimator-set", "device=cpu",
               "--estimator-set", f"mode={mode}", "--limit", str(a.agree_pairs), "--no-progress", "--out", str(d / "LOC.csv")]
        if mode == "onnx":
            cmd += ["--estimator-set", f"export_dir={tmp}"]
        if a.threads:
            cmd += ["--estimator-set", f"threads={a.threads}"]
        t = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT)
        wall = time.perf_counter() - t
        meta = json.loads((d / "LOC.meta.json").read_text())["summary"]
        out[mode] = (pd.read_csv(d / "LOC.csv"), pd.read_csv(d / "LOC.poses.csv"), meta, wall)
    le, pe, me, we = out["eager"]
    key = ["query_id", "slice"]
    for mode in modes[1:]:
        lf, pf, mf, wf = out[mode]
        p = pe.merge(pf, on=key, suffixes=("_e", "_f"))
        dxy = np.hypot(p.x_e - p.x_f, p.y_e - p.y_f)
        dh = np.abs((p.heading_e - p.heading_f + 180.0) % 360.0 - 180.0)
        m = le.merge(lf, on=["query_id", "ref_id"], suffixes=("_e", "_f"))
        same = (m.accepted_e == m.accepted_f).mean()
        fin = np.isfinite(m.lg_nfa_e) & np.isfinite(m.lg_nfa_f)
        dn = np.abs(m.lg_nfa_e - m.lg_nfa_f)[fin]
        print(f"localize {city} {mode} vs eager ({len(m)} pairs, {len(p)} slices): slices within 1 tile px "
              f"{np.mean(dxy <= 1):.1%} (max {dxy.max():.3g} px), heading within 1 deg {np.mean(dh <= 1):.1%} "
              f"(max {dh.max():.3g} deg), same accept {same:.1%}, |lg NFA diff| max "
              f"{dn.max() if len(dn) else float('nan'):.3g} ({int(fin.sum())} finite)")
        print(f"localize {city}: median s per pair eager {me['seconds_per_pair_median']:.2f}, {mode} "
              f"{mf['seconds_per_pair_median']:.2f} ({me['seconds_per_pair_median'] / mf['seconds_per_pair_median']:.2f}x); "
              f"wall incl. start-up {we:.0f} s vs {wf:.0f} s")


def loop_comparison(net, a):
    from sliceloc_loop import loop_forward

    B = a.pairs * a.slices
    g = torch.Generator().manual_seed(1)
    grd, sat = torch.randn(B, 3, 512, 512, generator=g), torch.randn(B, 3, 512, 512, generator=g)

    def ours():
        with torch.inference_mode():
            return net(grd, sat)

    public = copy.deepcopy(net).to(memory_format=torch.contiguous_format)
    for enc in (public.grd_efficientnet, public.sat_efficientnet):
        enc.set_swish(memory_efficient=True)  # the package's default swish, as the public code runs
    grd_c, sat_c = grd.contiguous(), sat.contiguous()

    def loop(model=public, x=grd_c, y=sat_c):
        with torch.inference_mode():
            return loop_forward(model, x, y)

    o = ours()
    for label, r in (("public layout", loop()), ("our layout", loop(net, grd, sat))):
        for i, name in ((1, "heatmap"), (2, "orientation")):
            d = (o[i] - r[i]).abs().max().item() / max(r[i].abs().max().item(), 1e-30)
            print(f"agreement {name} ({label}): max |ours - loop| / max |loop| = {d:.2e}")
            assert d < 1e-5, f"{name} disagrees"
    t_ours, t_loop = timed(ours, a.repeats), timed(loop, a.repeats)
    print(f"forward {B} slices: eager {t_ours:.2f} s, literal loop form {t_loop:.2f} s -> {t_loop / t_ours:.2f}x")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="a Slice-Loc checkpoint (default: seeded random weights)")
    ap.add_argument("--pairs", type=int, default=1, help="pairs per forward pass (x --slices)")
    ap.add_argument("--slices", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--agree-pairs", type=int, default=4, help="pairs per localize run (0: none)")
    ap.add_argument("--dress", nargs=2, metavar=("ROOT", "CITY"), help="a DReSS-D layout city for the agreement")
    ap.add_argument("--skip-forward", action="store_true")
    ap.add_argument("--modes", type=lambda v: v.split(","), default=["crop", "fast", "onnx", "bf16"],
                    help="forward modes timed beside eager (comma-separated; default crop,fast,onnx,bf16)")
    ap.add_argument("--loop", action="store_true", help="also the batched forward vs its loop form")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    net = load_sliceloc(a.weights, device="cpu") if a.weights else SliceLocNet().eval()
    print(f"weights: {a.weights or 'seeded random init'}; torch {torch.__version__}, {torch.get_num_threads()} thread(s)")
    with tempfile.TemporaryDirectory() as tmp:
        w = a.weights
        if not w:
            w = Path(tmp) / "model.pt"
            torch.save({"module." + k: v for k, v in net.state_dict().items()}, w)
        if not a.skip_forward:
            forward_modes(net, a, w, tmp)
        if a.loop:
            loop_comparison(net, a)
        if a.agree_pairs:
            sets = [(ROOT / "sample_data" / "vigor_synth", "SynthA")] + ([tuple(a.dress)] if a.dress else [])
            for root, city in sets:
                localize_runs(w, root, city, a, tmp)


if __name__ == "__main__":
    main()
