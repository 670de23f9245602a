"""The torch runtime every learned model shares: the device, threads and precision settings, and
ImageNet normalisation (one definition: the public Slice-Loc transforms, CCVPE and Sample4Geo all
normalise with these constants). torch is imported inside the functions, so the package imports
without it."""

from __future__ import annotations

import numpy as np

from slicecli.errors import SlicecliError

IMAGENET_MEAN = (0.485, 0.456, 0.406)  # RGB
IMAGENET_STD = (0.229, 0.224, 0.225)
PRECISIONS = ("float32", "float64")


def resolve_device(spec=None) -> str:
    """``auto`` (or None / empty) -> ``cuda`` when torch sees a GPU, else ``cpu``; anything else
    is returned as given (``cpu``, ``cuda:1``, ...)."""
    spec = str(spec or "auto")
    if spec != "auto":
        return spec
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def runtime_settings(d: dict, what: str):
    """The settings every learned estimator takes: ``(device, dtype)`` from ``device`` (auto =
    CUDA when available), ``precision`` (float32 | float64); ``threads`` sets torch's CPU threads."""
    import torch

    device = resolve_device(d.get("device"))
    if d.get("threads"):
        torch.set_num_threads(int(d["threads"]))
    precision = str(d.get("precision") or "float32")
    if precision not in PRECISIONS:
        raise SlicecliError(f"{what} precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return device, (torch.float64 if precision == "float64" else torch.float32)


def imagenet_tensor(rgb, dtype=None):
    """(B, H, W, 3) uint8 RGB -> (B, 3, H, W) float32 ImageNet-normalised tensor (torchvision's
    ToTensor + Normalize: ``(x / 255 - mean) / std``), cast to ``dtype`` when given."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float().div_(255.0)
    x = (x - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return x if dtype is None else x.to(dtype)


AMP = ("bf16", "fp16")
BF16_CPU_FLAGS = ("avx512_bf16", "amx_bf16")  # /proc/cpuinfo flags of CPUs with bf16 units


def cpu_flags(path="/proc/cpuinfo") -> set:
    """The CPU feature flags the kernel reports (empty where the file is missing)."""
    try:
        with open(path) as fh:
            for line in fh:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def check_amp(amp, device: str, flags=None):
    """The autocast dtype of ``--amp`` (None: fp32, no autocast) on ``device``; refuses, in one
    line, fp16 off CUDA (it needs a grad scaler, CUDA only here) and bf16 where the hardware has
    no bf16 units (a CPU without ``avx512_bf16`` / ``amx_bf16``: emulated bf16 is slower than
    fp32; a GPU without bf16). ``flags``: the CPU flags (default :func:`cpu_flags`)."""
    if amp is None:
        return None
    import torch

    if amp not in AMP:
        raise SlicecliError(f"--amp must be one of {', '.join(AMP)}, got {amp!r}")
    cuda = str(device).startswith("cuda")
    if amp == "fp16":
        if not cuda:
            raise SlicecliError(f"--amp fp16 needs a CUDA device (fp16 training with a grad scaler), not {device}")
        return torch.float16
    if cuda:
        if not torch.cuda.is_bf16_supported():
            raise SlicecliError(f"--amp bf16: the GPU {torch.cuda.get_device_name(torch.device(device))} has no bf16 support")
    else:
        have = cpu_flags() if flags is None else set(flags)
        if not have & set(BF16_CPU_FLAGS):
            raise SlicecliError("--amp bf16: this CPU has no bf16 units (neither avx512_bf16 nor amx_bf16 in "
                                "/proc/cpuinfo flags); bf16 would be emulated, slower than fp32")
    return torch.bfloat16
