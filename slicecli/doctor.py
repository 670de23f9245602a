"""Stage: doctor -- what this machine has and what slicecli will use on it, each choice with its
one-line reason: the CPU (model, cores, the flags the kernels and ``precision=bf16`` depend on),
memory, the versions of the libraries slicecli can use (torch, ONNX Runtime, Ray, numba, FAISS,
timm / torchvision, Chromium for the browser tests), a GPU, and per estimator whether it runs
here, on which device, in which ``mode`` and ``precision`` by default (:func:`main`).

Nothing is changed or written; a library that is missing or fails to import is reported, not
raised. Meant for bug reports: ``slicecli doctor --json``.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import os
import platform
import shutil
import subprocess
import sys

from slicecli.errors import SlicecliError, first_line
from slicecli.learned.runtime import CPU_BF16_FLAGS, cpu_flags
from slicecli.models.catalog import BEST_ESTIMATOR, DEFAULT_WEIGHTS, bundle_root, default_estimator, recipes

# the CPU flags that change what runs fast here: the vector width numpy / oneDNN / ONNX Runtime
# kernels take, and the bf16 units precision=bf16 needs (runtime.CPU_BF16_FLAGS)
FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", *CPU_BF16_FLAGS, "amx_tile")
# distribution name -> module imported to see that it works (None: the version is enough)
PACKAGES = {"numpy": "numpy", "scipy": "scipy", "pandas": "pandas", "opencv-python-headless": "cv2",
            "faiss-cpu": "faiss", "numba": "numba", "pyproj": "pyproj", "torch": "torch",
            "efficientnet-pytorch": "efficientnet_pytorch", "torchvision": "torchvision", "timm": "timm",
            "onnxruntime": "onnxruntime", "onnx": None, "ray": None, "selenium": None}
BINARIES = ("chromium", "chromedriver")


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _memory_gib() -> float | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return round(int(line.split()[1]) / 2**20, 1)
    except (OSError, ValueError):
        pass
    return None


def machine() -> dict:
    """CPU model, usable cores, memory (GiB), the :data:`FLAGS` present, OS and Python."""
    flags = cpu_flags()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": _cpu_model(), "arch": platform.machine(), "cores": cores, "memory_gib": _memory_gib(),
            "flags": {f: f in flags for f in FLAGS}, "os": platform.platform(), "python": sys.version.split()[0],
            "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE")}


def package(dist: str, module: str | None) -> dict:
    """``{"version", "ok", "error"}`` of one library: installed (its metadata) and, where
    ``module`` is given, importable (a torchvision built for another torch is installed but
    fails to import)."""
    try:
        version = importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return {"version": None, "ok": False, "error": "not installed"}
    if module is None:
        return {"version": version, "ok": True, "error": None}
    try:
        importlib.import_module(module)
    except Exception as exc:  # noqa: BLE001  any import failure is what the user needs to see
        return {"version": version, "ok": False, "error": f"{type(exc).__name__}: {first_line(exc)}"[:200]}
    return {"version": version, "ok": True, "error": None}


def binary(name: str) -> dict:
    path = shutil.which(name)
    if path is None:
        return {"version": None, "ok": False, "error": "not on PATH"}
    try:
        out = subprocess.run([path, "--version"], capture_output=True, text=True, timeout=20).stdout.strip()
    except (OSError, subprocess.SubprocessError) as exc:
        return {"version": None, "ok": False, "error": f"{path} --version failed: {exc}"}
    return {"version": out.splitlines()[0] if out else "", "ok": True, "error": None, "path": path}


def gpu(torch_ok: bool) -> dict:
    """The CUDA devices torch sees (none without torch)."""
    if not torch_ok:
        return {"cuda": False, "devices": [], "why": "torch is not installed or does not import"}
    import torch

    try:
        if not torch.cuda.is_available():
            return {"cuda": False, "devices": [], "why": f"torch {torch.__version__} sees no CUDA device"
                    + ("" if torch.version.cuda else " (a CPU-only build)")}
        devs = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
        return {"cuda": True, "devices": devs, "bf16": bool(torch.cuda.is_bf16_supported()),
                "why": f"{len(devs)} device(s)"}
    except Exception as exc:  # noqa: BLE001  a broken driver is reported, not raised
        return {"cuda": False, "devices": [], "why": f"CUDA query failed: {type(exc).__name__}: {exc}"[:200]}


def _choice(what, uses, why) -> dict:
    return {"what": what, "uses": uses, "why": why}


def estimators(pk: dict, gp: dict, mach: dict) -> list:
    """Per registered estimator: does it run here, and with which device, mode and precision by
    default (each with its reason)."""
    from slicecli.estimators.registry import REGISTRY

    torch_ok, effnet_ok, ort = pk["torch"]["ok"], pk["efficientnet-pytorch"]["ok"], pk["onnxruntime"]
    device = "cuda" if gp["cuda"] else "cpu"
    dev_why = "device=auto: " + ("torch sees a GPU" if gp["cuda"] else "no GPU, so the CPU")
    bf16_hw = (gp.get("bf16", False) if gp["cuda"] else any(mach["flags"].get(f) for f in CPU_BF16_FLAGS))
    bf16 = ("precision=bf16 possible (" + ("the GPU has bf16" if gp["cuda"] else "the CPU has "
            + ", ".join(f for f in CPU_BF16_FLAGS if mach["flags"].get(f))) + "); float32 is the default"
            if bf16_hw else "precision=bf16 refused here (no bf16 units: it would be emulated, slower)")
    onnx = (f"mode=onnx available (onnxruntime {ort['version']})" if ort["ok"]
            else "mode=onnx unavailable (pip install 'slicecli[onnx]')")
    need_torch = "needs torch (pip install 'slicecli[learned]')"
    rows = {
        "bev": dict(runs=True, device="cpu", mode="-", precision="float32",
                    why="training-free: NumPy and OpenCV on the CPU"),
        "csv": dict(runs=True, device="-", mode="-", precision="-", why="reads precomputed slice poses"),
        "oracle": dict(runs=True, device="-", mode="-", precision="-", why="the truth plus noise (experiments)"),
        "bev-net": dict(runs=torch_ok, device="cpu", mode="-", precision="float32",
                        why=(f"weights default to the shipped {DEFAULT_WEIGHTS['bev-net']}; runs on the CPU (its "
                             "inputs are CPU tensors)") if torch_ok else need_torch),
        "ccvpe": dict(runs=torch_ok, device=device, mode="eager", precision="float32",
                      why=f"{dev_why}; {onnx}" if torch_ok else need_torch),
        "slice-loc": dict(runs=torch_ok and effnet_ok, device=device, mode="fast", precision="float32",
                          why=(f"{dev_why}; {onnx}; {bf16}" if torch_ok and effnet_ok else
                               need_torch if not torch_ok else "needs efficientnet-pytorch (pip install "
                               "'slicecli[learned]')")),
    }
    out = []
    for name in sorted(REGISTRY):
        r = rows.get(name, dict(runs=None, device="?", mode="?", precision="?", why="not described by doctor"))
        out.append({"name": name, **r})
    return out


def choices(pk: dict, mach: dict) -> list:
    """The other defaults slicecli takes on this machine, each with its reason."""
    from slicecli.osa import NUMBA_MIN_QUERIES

    est, why = default_estimator()
    numba = pk["numba"]
    out = [_choice("locate's estimator", est, why),
           _choice("OSA-CVL backend (auto)", f"numba from {NUMBA_MIN_QUERIES} queries, numpy below" if numba["ok"]
                   else "numpy", f"numba {numba['version']} imports" if numba["ok"] else f"numba: {numba['error']}"),
           _choice("local executor", f"up to {mach['cores']} worker processes", "the cores this process may use"),
           _choice("ray executor", "available" if pk["ray"]["ok"] else "unavailable",
                   f"ray {pk['ray']['version']}" if pk["ray"]["ok"] else "pip install 'slicecli[ray]'"),
           _choice("retrieval encoders", ", ".join(["polar"] + (["learned"] if pk["torch"]["ok"] else [])
                                                   + (["sample4geo"] if pk["timm"]["ok"] else [])),
                   "sample4geo needs timm and a torchvision matching torch"
                   + (f" (timm: {pk['timm']['error']})" if not pk["timm"]["ok"] else "")
                   + ("" if pk["torch"]["ok"] else "; learned needs torch"))]
    if mach["openblas_coretype"]:
        out.append(_choice("OpenBLAS kernel", mach["openblas_coretype"],
                           "OPENBLAS_CORETYPE is set in the environment: numpy's BLAS uses that core type"))
    try:
        root = bundle_root()
        out.append(_choice("shipped models and recipes", str(root),
                           f"{len(recipes())} recipes; {BEST_ESTIMATOR} and the other models by name (slicecli models)"))
    except SlicecliError as exc:
        out.append(_choice("shipped models and recipes", "missing", exc.message))
    return out


def main(conf=None) -> dict:
    """The doctor's report as one JSON-able dict: ``slicecli`` (version), ``machine``,
    ``packages`` (distribution -> version / ok / error), ``binaries``, ``gpu``, ``estimators``
    (per estimator: runs, device, mode, precision, why) and ``choices`` (what / uses / why)."""
    import slicecli

    mach = machine()
    pk = {d: package(d, m) for d, m in PACKAGES.items()}
    gp = gpu(pk["torch"]["ok"])
    return {"slicecli": slicecli.__version__, "machine": mach, "packages": pk,
            "binaries": {b: binary(b) for b in BINARIES}, "gpu": gp, "estimators": estimators(pk, gp, mach),
            "choices": choices(pk, mach)}
