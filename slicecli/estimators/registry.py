"""The estimator registry: names -> ``"module:Class"`` strings, resolved on first use (importing
this module imports no estimator; the learned ones need torch)."""

from __future__ import annotations

from importlib import import_module

from slicecli.errors import SlicecliError
from slicecli.models.catalog import estimator_weights

REGISTRY = {
    "bev": "slicecli.estimators.bev:BevEstimator",
    "csv": "slicecli.estimators.csv:CsvEstimator",
    "oracle": "slicecli.estimators.oracle:OracleEstimator",
    "ccvpe": "slicecli.learned.ccvpe.estimator:CCVPEEstimator",
    "slice-loc": "slicecli.learned.sliceloc.estimator:SliceLocEstimator",
    "bev-net": "slicecli.learned.bevnet.estimator:BevNetEstimator",
}


def estimator_class(name: str) -> type:
    """The class registered as ``name`` (its module imported now); unknown names are errors."""
    if name not in REGISTRY:
        raise SlicecliError(f"unknown estimator {name!r}; known: {', '.join(sorted(REGISTRY))}")
    module, cls = REGISTRY[name].split(":")
    return getattr(import_module(module), cls)


def get_estimator(name: str, conf: dict | None = None):
    """The estimator ``name`` built from its ``--estimator-set`` settings ``conf``; a shipped
    model's name works as a weights path, and an estimator with a shipped default model needs no
    ``weights`` (:func:`slicecli.models.estimator_weights`)."""
    return estimator_class(name)(estimator_weights(name, conf))


def estimator_names() -> str:
    """The registered names as help texts list them (``bev | bev-net | ...``)."""
    return " | ".join(sorted(REGISTRY))
