"""Slice-net checkpoints: save (atomically) and strict load.

A project checkpoint is a ``torch.save`` of ``{"config": {"model": SliceNetConf dict,
"train": TrainConf dict}, "state_dict", "epoch", "optimizer", "metrics"}``. :func:`load_model`
also takes a plain ``state_dict`` (or ``{"state_dict": ...}`` / ``{"model": ...}``), e.g. from
DDP training (a ``module.`` prefix is stripped), given the config it was trained with.
Loading is always strict: a file that does not fit the network raises a one-line
:class:`SlicecliError` listing the first missing, unexpected and shape-mismatched keys with
their counts — never a silent ``strict=False``.
"""

from __future__ import annotations

from pathlib import Path

from slicecli.errors import SlicecliError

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
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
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


def check_state_dict(model, sd: dict, path=None, what: str = "slice net"):
    """Raise SlicecliError unless ``sd`` has exactly the model's keys and shapes."""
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


def model_conf_of(obj: dict, config=None):
    """The SliceNetConf of a checkpoint: ``config`` (a name, a dict or a SliceNetConf) wins,
    else the checkpoint's own ``config['model']``."""
    from slicecli.learned.model import SliceNetConf, make_conf

    if isinstance(config, SliceNetConf):
        return config
    if isinstance(config, str):
        return make_conf(config)
    if isinstance(config, dict):
        return SliceNetConf.from_dict(config)
    c = obj.get("config")
    if isinstance(c, dict) and isinstance(c.get("model"), dict):
        return SliceNetConf.from_dict(c["model"])
    return None


def load_model(path, config=None, map_location="cpu"):
    """(SliceNet in eval mode, the checkpoint dict) from ``path``.

    config: needed for plain state_dicts (``tiny``, ``paper``, a dict or a SliceNetConf); a
    project checkpoint carries its own.
    """
    from slicecli.learned.model import SliceNet

    obj = read_checkpoint(path, map_location)
    try:
        conf = model_conf_of(obj, config)
    except SlicecliError as exc:
        raise SlicecliError(f"bad config in checkpoint: {exc}", path=path) from None
    if conf is None:
        raise SlicecliError("checkpoint has no config (a plain state_dict): give the one it was trained with, "
                            "e.g. --estimator-set config=tiny", path=path)
    sd = extract_state_dict(obj, path)
    model = SliceNet(conf)
    check_state_dict(model, sd, path)
    model.load_state_dict(sd, strict=True)
    model.eval()
    return model, obj


def strip_checkpoint(src, dst) -> Path:
    """Copy of a project checkpoint without the optimizer state (~1/3 of the size: for shipping
    weights; ``--resume`` from it starts a fresh optimizer). Written atomically."""
    import torch

    from slicecli.atomic import atomic_path

    obj = read_checkpoint(src)
    obj = {**obj, "optimizer": None}
    with atomic_path(dst, ".pt.tmp") as tmp:
        torch.save(obj, tmp)
    return Path(dst)
