"""The ``sample4geo`` encoder: timm ``convnext_base`` with a public Sample4Geo checkpoint (SPEC 5.5;
needs the optional extra ``learned``: torch and timm), and the strict state-dict loading it uses."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError, first_line
from slicecli.learned.runtime import imagenet_tensor, resolve_device
from slicecli.retrieval.encoders.base import Encoder
from slicecli.retrieval.imageio import progress_bar, read_rgb


def diff_state_dict(model_keys_shapes: dict, state_dict: dict, *, prefix: str = "model.",
                     allowed_extra=("logit_scale",)):
    """Compare checkpoint keys (``prefix`` + model key) with the model's.

    model_keys_shapes: {model key: shape tuple}. Returns ``(missing, unexpected, mismatched)``:
    model keys absent from the checkpoint, checkpoint keys the model does not have (except
    ``allowed_extra``), and ``(key, checkpoint shape, model shape)`` of keys of another shape.
    """
    ck = {}
    for k, v in state_dict.items():
        if k in allowed_extra:
            continue
        ck[k] = tuple(getattr(v, "shape", ()))
    want = {prefix + k: tuple(s) for k, s in model_keys_shapes.items()}
    missing = sorted(k for k in want if k not in ck)
    unexpected = sorted(k for k in ck if k not in want)
    mismatched = sorted((k, ck[k], want[k]) for k in want if k in ck and ck[k] != want[k])
    return missing, unexpected, mismatched


def key_report(missing, unexpected, mismatched, *, show: int = 5) -> str:
    """A one-line readable summary of :func:`diff_state_dict`'s result ('' when it fits)."""
    def few(items):
        items = list(items)
        more = f", ... (+{len(items) - show})" if len(items) > show else ""
        return ", ".join(items[:show]) + more

    parts = []
    if missing:
        parts.append(f"{len(missing)} missing key(s): {few(missing)}")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected key(s): {few(unexpected)}")
    if mismatched:
        parts.append(f"{len(mismatched)} shape mismatch(es): "
                     + few(f"{k} {list(a)} vs model {list(b)}" for k, a, b in mismatched))
    return "; ".join(parts)


def unwrap_state_dict(obj, path=None) -> dict:
    """The tensor dict of a loaded checkpoint: a plain state_dict, or one under 'state_dict' /
    'model_state_dict'; a DDP 'module.' prefix is removed."""
    if isinstance(obj, dict):
        for k in ("state_dict", "model_state_dict"):
            if k in obj and isinstance(obj[k], dict):
                obj = obj[k]
                break
    if not isinstance(obj, dict) or not obj or not all(isinstance(k, str) for k in obj):
        raise SlicecliError("checkpoint is not a state_dict (a dict of named tensors)", path=path)
    if all(k.startswith("module.") for k in obj):
        obj = {k[len("module."):]: v for k, v in obj.items()}
    return obj


def load_strict(model, state_dict: dict, *, prefix: str = "model.", path=None, what="timm convnext_base"):
    """Load ``state_dict`` (keys ``prefix`` + model keys, plus ``logit_scale``) into ``model``
    after a strict key and shape check; a mismatch raises a one-line SlicecliError listing the
    missing, unexpected and mismatched keys (never a silent ``strict=False``)."""
    own = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    missing, unexpected, mismatched = diff_state_dict(own, state_dict, prefix=prefix)
    if missing or unexpected or mismatched:
        hint = ""
        if missing and len(missing) == len(own):
            sample = ", ".join(sorted(state_dict)[:3])
            hint = f" (no key starts with {prefix!r}; the file's keys look like: {sample})"
        raise SlicecliError(f"checkpoint does not fit {what}: "
                            f"{key_report(missing, unexpected, mismatched)}{hint}", path=path)
    sub = {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}
    model.load_state_dict(sub, strict=True)
    return model


def import_timm():
    try:
        import timm
    except ImportError as exc:
        if getattr(exc, "name", None) not in (None, "timm"):  # timm is there, one of its imports is not
            raise SlicecliError(f"timm is installed but cannot be imported ({exc}); timm >= 0.9 imports "
                                "torchvision: install the torchvision build matching your torch") from None
        raise SlicecliError(f"encoder 'sample4geo' needs timm ({exc}): pip install timm "
                            "(or the optional extra: pip install 'slicecli[sample4geo]')") from None
    return timm


@dataclass
class Sample4GeoSettings:
    """The ``--encoder-opt`` settings of :class:`Sample4GeoEncoder`: ``device`` auto | cpu |
    cuda[:N] (auto: cuda when there is one); ``batch_size`` images per forward pass; ``fp16``
    autocast (None: on a GPU only)."""

    device: str = "auto"
    batch_size: int = 32
    fp16: bool | None = None


class Sample4GeoEncoder(Encoder):
    """Sample4Geo (VIGOR) ConvNeXt-Base: one backbone for both views, 1024-d, L2-normalised.

    Satellite tiles resized to 384 x 384, panoramas to 384 x 768 (H x W), ImageNet
    normalisation, batched; fp16 autocast on a GPU. ``model_factory`` (tests) replaces
    ``timm.create_model('convnext_base', pretrained=False, num_classes=0)``.
    """

    name = "sample4geo"
    dim = 1024
    SAT_SIZE = (384, 384)
    GROUND_SIZE = (384, 768)

    def __init__(self, weights, *, device: str = Sample4GeoSettings.device,
                 batch_size: int = Sample4GeoSettings.batch_size, model_factory=None,
                 fp16: bool | None = Sample4GeoSettings.fp16):
        if weights is None:
            raise SlicecliError("encoder 'sample4geo' needs --weights CHECKPOINT.pth (a Sample4Geo VIGOR state_dict)")
        self.path = Path(weights)
        if not self.path.is_file():
            raise SlicecliError("Sample4Geo checkpoint not found", path=self.path)
        try:
            import torch
        except ImportError as exc:
            raise SlicecliError(f"encoder 'sample4geo' needs torch ({exc}): pip install 'slicecli[learned]'") from None
        if model_factory is None:
            timm = import_timm()
            model_factory = lambda: timm.create_model("convnext_base", pretrained=False, num_classes=0)  # noqa: E731
        self.device = resolve_device(device)
        self.fp16 = (self.device.startswith("cuda")) if fp16 is None else bool(fp16)
        self.batch_size = int(batch_size)
        try:
            sd = torch.load(self.path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises many kinds here
            msg = first_line(exc)
            raise SlicecliError(f"cannot load checkpoint ({msg[:200]})", path=self.path) from None
        sd = unwrap_state_dict(sd, self.path)
        model = model_factory()
        load_strict(model, sd, path=self.path)
        self.model = model.to(self.device).eval()
        with torch.no_grad():
            probe = self.model(torch.zeros(1, 3, 64, 64, device=self.device))
        self.dim = int(probe.shape[-1])
        h = hashlib.sha256()
        with open(self.path, "rb") as fh:
            h.update(fh.read(1 << 20))
        h.update(str(self.path.stat().st_size).encode())
        self._digest = h.hexdigest()[:16]

    def fingerprint(self) -> str:
        return (f"sample4geo:convnext_base:dim={self.dim}:ckpt-sha256-1MiB={self._digest}:"
                f"sat={self.SAT_SIZE[0]}x{self.SAT_SIZE[1]}:ground={self.GROUND_SIZE[0]}x{self.GROUND_SIZE[1]}:"
                f"{'fp16' if self.fp16 else 'fp32'}")

    def _prep(self, path, size):
        import cv2

        img = read_rgb(path)
        img = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_AREA
                         if img.shape[0] > size[0] else cv2.INTER_LINEAR)
        return imagenet_tensor(img[None])[0].numpy()

    def _encode(self, paths, size, desc):
        import torch
        from concurrent.futures import ThreadPoolExecutor

        paths = list(paths)
        out = np.empty((len(paths), self.dim), np.float32)
        with progress_bar(desc, len(paths), self.progress) as adv, ThreadPoolExecutor(4) as pool:
            batches = [paths[i:i + self.batch_size] for i in range(0, len(paths), self.batch_size)]
            nxt = pool.map(lambda b: np.stack([self._prep(p, size) for p in b]), batches)
            a = 0
            for arr in nxt:
                x = torch.from_numpy(arr).to(self.device)
                with torch.no_grad(), torch.autocast(device_type="cuda" if self.device.startswith("cuda") else "cpu",
                                                     dtype=torch.float16, enabled=self.fp16):
                    y = self.model(x)
                y = torch.nn.functional.normalize(y.float(), dim=-1)
                out[a:a + len(arr)] = y.cpu().numpy()
                a += len(arr)
                adv(len(arr))
        return out

    def encode_queries(self, paths, ids=None):
        return self._encode(paths, self.GROUND_SIZE, "sample4geo: panoramas")

    def encode_tiles(self, paths, ids=None):
        return self._encode(paths, self.SAT_SIZE, "sample4geo: tiles")
