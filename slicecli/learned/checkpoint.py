"""Checkpoints of every learned model: save (atomically), read, and strict state-dict loads.

A project checkpoint is a ``torch.save`` of ``{"config": {"model": ..., "train": ...},
"state_dict", "epoch", "optimizer", "metrics"}`` (:func:`save_checkpoint`; each family says
what its ``config`` holds). :func:`extract_state_dict` also takes a plain ``state_dict`` (or
``{"state_dict": ...}`` / ``{"model": ...}``), e.g. from DDP training (a ``module.`` prefix is
stripped). Loading is always strict: a file that does not fit the network raises a one-line
:class:`SlicecliError` listing the first missing, unexpected and shape-mismatched keys with
their counts — never a silent ``strict=False``. This module builds no model: the families
(:mod:`slicecli.learned.ccvpe`, :mod:`slicecli.learned.sliceloc`) build theirs and call it.
"""

from __future__ import annotations

from pathlib import Path

from slicecli.errors import SlicecliError, first_line

_SHOW = 4  # keys named per kind of mismatch


def save_checkpoint(path, model, *, config: dict, epoch: int, optimizer=None, metrics=None, extra=None) -> Path:
    """Write ``path`` atomically (a crash never leaves a truncated checkpoint)."""
    import torch

    from slicecli.atomic import atomic_path

    ckpt = {"config": config, "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
            "epoch": int(epoch), "optimizer": optimizer.state_dict() if optimizer is not None else None,
            "metrics": metrics or {}}
    if extra:
        ckpt.update(extra)
    with atomic_path(path, ".pt.tmp") as tmp:
        torch.save(ckpt, tmp)
    return Path(path)


def read_checkpoint(path, map_location="cpu") -> dict:
    """The raw object of a checkpoint file (tensors and plain Python only: ``weights_only``)."""
    import torch

    p = Path(path)
    if not p.is_file():
        raise SlicecliError("checkpoint not found", path=p)
    try:
        obj = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as exc:
        msg = first_line(exc)
        raise SlicecliError(f"not a readable torch checkpoint ({msg[:200]})", path=p) from None
    if not isinstance(obj, dict):
        raise SlicecliError(f"checkpoint holds a {type(obj).__name__}, expected a dict", path=p)
    return obj


def _is_tensor_map(d) -> bool:
    import torch

    return isinstance(d, dict) and bool(d) and all(isinstance(v, torch.Tensor) for v in d.values())


def extract_state_dict(obj: dict, path=None) -> dict:
    """The state_dict of a project checkpoint, a ``{"state_dict"|"model": ...}`` wrapper or a
    plain state_dict, with a DDP ``module.`` prefix stripped."""
    sd = None
    for key in ("state_dict", "model"):
        if _is_tensor_map(obj.get(key)):
            sd = obj[key]
            break
    if sd is None and _is_tensor_map(obj):
        sd = obj
    if sd is None:
        raise SlicecliError("no state_dict in checkpoint (expected a project checkpoint or a dict of tensors)", path=path)
    if all(k.startswith("module.") for k in sd):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    return sd


def read_state_dict(path, map_location="cpu") -> dict:
    """The state_dict in a checkpoint file: a project checkpoint, plain, DDP (``module.`` keys),
    or wrapped in a dict under ``state_dict`` / ``model``."""
    return extract_state_dict(read_checkpoint(path, map_location), path)


def check_state_dict(model, sd: dict, path, what: str):
    """Raise SlicecliError unless ``sd`` has exactly the model's keys and shapes; the message
    says the file (``path``) does not fit ``what`` (e.g. "slice net")."""
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    shapes = [f"{k} {tuple(sd[k].shape)} vs {tuple(own[k].shape)}" for k in own
              if k in sd and tuple(sd[k].shape) != tuple(own[k].shape)]
    if not (missing or unexpected or shapes):
        return

    def part(name, items):
        if not items:
            return None
        more = f", ... (+{len(items) - _SHOW})" if len(items) > _SHOW else ""
        return f"{len(items)} {name} ({', '.join(items[:_SHOW])}{more})"

    parts = [p for p in (part("missing", missing), part("unexpected", unexpected),
                         part("shape mismatch(es) file vs model", shapes)) if p]
    raise SlicecliError(f"checkpoint does not fit the {what}: " + "; ".join(parts), path=path)


def load_state_dict_strict(model, sd: dict, path, what: str):
    """:func:`check_state_dict`, then ``model.load_state_dict(sd, strict=True)``; returns ``model``."""
    check_state_dict(model, sd, path, what)
    model.load_state_dict(sd, strict=True)
    return model


def strip_checkpoint(src, dst, model: dict | None = None) -> Path:
    """Copy of a project checkpoint without the optimizer state (~1/3 of the size: for shipping
    weights; ``--resume`` from it starts a fresh optimizer). Written atomically. ``model``:
    values that replace keys of the checkpoint's model config, the weights unchanged (e.g. a
    bev-net's search ``range_m``: the same fully convolutional nets on a larger BEV); a key the
    config does not have is an error."""
    import torch

    from slicecli.atomic import atomic_path

    obj = read_checkpoint(src)
    obj = {**obj, "optimizer": None}
    if model:
        conf = (obj.get("config") or {}).get("model") if isinstance(obj.get("config"), dict) else None
        if not isinstance(conf, dict):
            raise SlicecliError("no model config to change (not a project checkpoint)", path=src)
        unknown = sorted(set(model) - set(conf))
        if unknown:
            raise SlicecliError(f"the model config has no key(s) {', '.join(unknown)} (it has {', '.join(conf)})",
                                path=src)
        obj["config"] = {**obj["config"], "model": {**conf, **model}}
    with atomic_path(dst, ".pt.tmp") as tmp:
        torch.save(obj, tmp)
    return Path(dst)
