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
BF16 = "bf16"  # float32 weights, bfloat16 autocast: only where the hardware has bf16 units
CPU_BF16_FLAGS = ("avx512_bf16", "amx_bf16")  # /proc/cpuinfo flags of x86 bf16 units


def resolve_device(spec=None) -> str:
    """``auto`` (or None / empty) -> ``cuda`` when torch sees a GPU, else ``cpu``; anything else
    is returned as given (``cpu``, ``cuda:1``, ...)."""
    spec = str(spec or "auto")
    if spec != "auto":
        return spec
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def runtime_settings(d: dict, what: str, bf16: bool = False):
    """The settings every learned estimator takes: ``(device, dtype)`` from ``device`` (auto =
    CUDA when available), ``precision`` (float32 | float64, and ``bf16`` where the caller runs
    its forward under :func:`autocast`: then dtype is float32, the weights' type); ``threads``
    sets torch's CPU threads. bf16 on hardware without bf16 units is refused
    (:func:`check_bf16`): emulated, it is slower than float32 (measured 2x on an AVX-512 CPU)."""
    import torch

    device = resolve_device(d.get("device"))
    if d.get("threads"):
        torch.set_num_threads(int(d["threads"]))
    precision = str(d.get("precision") or "float32")
    allowed = PRECISIONS + ((BF16,) if bf16 else ())
    if precision not in allowed:
        raise SlicecliError(f"{what} precision must be one of {', '.join(allowed)}, got {precision!r}")
    if precision == BF16:
        check_bf16(device, f"{what} precision=bf16")
    return device, (torch.float64 if precision == "float64" else torch.float32)


def cpu_flags(cpuinfo: str = "/proc/cpuinfo") -> set[str]:
    """The CPU feature flags the kernel reports (the first ``flags`` line); empty when unknown."""
    try:
        with open(cpuinfo) as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def check_bf16(device: str, what: str, flags: set[str] | None = None) -> None:
    """Refuse bf16 in one line where it has no hardware: a CPU whose flags have none of
    :data:`CPU_BF16_FLAGS` (emulated bf16 is slower than float32), a CUDA GPU without bf16
    (before Ampere). ``what`` names the setting in the message (``"slice-loc precision=bf16"``,
    ``"--amp bf16"``); ``flags``: the CPU flags (default :func:`cpu_flags`)."""
    import torch

    if str(device).startswith("cuda"):
        if not torch.cuda.is_bf16_supported():
            raise SlicecliError(f"{what}: this GPU has no bf16 support; use float32")
        return
    if str(device) != "cpu":
        raise SlicecliError(f"{what} runs on the CPU or CUDA, not on {device!r}")
    flags = cpu_flags() if flags is None else set(flags)
    if not flags & set(CPU_BF16_FLAGS):
        raise SlicecliError(f"{what}: this CPU has no bf16 units (/proc/cpuinfo flags lack "
                            f"{' and '.join(CPU_BF16_FLAGS)}); bf16 would be emulated, slower than float32")


def autocast(device: str, precision):
    """The context a forward runs in, on the device's type (cpu / cuda): bfloat16 autocast for
    ``precision=bf16``, autocast to ``precision`` when it is a torch dtype (training's ``--amp``:
    :func:`check_amp`), else (float32, float64, None) nothing."""
    import contextlib

    import torch

    dtype = torch.bfloat16 if precision == BF16 else precision if isinstance(precision, torch.dtype) else None
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=str(device).split(":")[0], dtype=dtype)


def imagenet_tensor(rgb, dtype=None):
    """(B, H, W, 3) uint8 RGB -> (B, 3, H, W) float32 ImageNet-normalised tensor (torchvision's
    ToTensor + Normalize: ``(x / 255 - mean) / std``), cast to ``dtype`` when given."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float().div_(255.0)
    x = (x - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return x if dtype is None else x.to(dtype)


AMP = ("bf16", "fp16")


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
    check_bf16(device, "--amp bf16", flags)
    return torch.bfloat16
