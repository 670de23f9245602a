"""The learned model families by name, and which one trains a ``--config`` (lazy: resolving a
name imports that family only).

* ``ccvpe``: the project's CCVPE-style slice network (:mod:`slicecli.learned.ccvpe`), configs
  ``tiny``, ``tiny-pano``, ``tiny-match`` (with the no-match bin) and ``paper`` (EfficientNet-B0 at 512 px); ``--estimator ccvpe``;
* ``slice-loc``: the published Slice-Loc network (:mod:`slicecli.learned.sliceloc`), config
  ``slice-loc``; ``--estimator slice-loc``;
* ``bev-net``: learned matching features for bev's search (:mod:`slicecli.learned.bevnet`),
  config ``bev-net``; ``--estimator bev-net``.

Each family's ``train`` module has the same ``main(root, cities, split, val_split, out, *,
config, sets, init, resume, threads, device, progress, console, amp=None, workers=0) -> metrics``
(``train slice`` passes ``amp`` / ``workers`` only when given).
"""

from __future__ import annotations

from importlib import import_module
from pathlib import Path

from slicecli.errors import SlicecliError

TRAINERS = {"ccvpe": "slicecli.learned.ccvpe.train", "slice-loc": "slicecli.learned.sliceloc.train",
            "bev-net": "slicecli.learned.bevnet.train"}
CONFIGS = {"tiny": "ccvpe", "tiny-pano": "ccvpe", "tiny-match": "ccvpe", "paper": "ccvpe", "slice-loc": "slice-loc",
           "bev-net": "bev-net"}


def checkpoint_family(path) -> str | None:
    """The family whose trainer wrote the checkpoint at ``path`` (None: no such file)."""
    if not Path(path).is_file():
        return None
    from slicecli.learned.checkpoint import read_checkpoint

    c = read_checkpoint(path).get("config") or {}
    name = (c.get("model") or {}).get("name") if isinstance(c, dict) else None
    return name if name in ("slice-loc", "bev-net") else "ccvpe"


def trainer_for(config: str, resume_from=None):
    """The ``train`` module of the family of ``config``; with ``resume_from`` (the ``--out`` of
    ``--resume``) the family of that checkpoint when it exists (its config wins)."""
    family = (checkpoint_family(resume_from) if resume_from is not None else None) or CONFIGS.get(config)
    if family is None:
        raise SlicecliError(f"unknown learned config {config!r}; known: {', '.join(CONFIGS)}")
    return import_module(TRAINERS[family])
