"""The estimator registry: lazy (importing it imports no estimator, no torch), every name
resolves to a class with the protocol's attributes, unknown names are one-line errors."""
import subprocess
import sys

import pytest

from slicecli.errors import SlicecliError
from slicecli.estimators import REGISTRY, Estimator, estimator_class, get_estimator


def test_importing_the_registry_imports_no_estimator():
    code = ("import sys, slicecli.estimators as e; "
            "print(sorted(m for m in sys.modules if m.startswith(('slicecli.learned', 'slicecli.estimators.', 'torch'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    # the protocol and the registry's names, and no estimator module, learned code or torch
    assert out.strip() == "['slicecli.estimators.base', 'slicecli.estimators.registry']"


@pytest.mark.parametrize("name", ["bev", "csv", "oracle"])
def test_names_resolve_to_estimator_classes(name):
    cls = estimator_class(name)
    assert issubclass(cls, Estimator) and cls.name == name and cls.batched is False


def test_learned_estimators_are_batched():
    pytest.importorskip("torch")
    for name in ("ccvpe", "slice-loc"):
        cls = estimator_class(name)
        assert issubclass(cls, Estimator) and cls.name == name and cls.batched is True
    # bev-net runs bev's per-pair search on learned features: per pair, like bev
    cls = estimator_class("bev-net")
    assert issubclass(cls, Estimator) and cls.name == "bev-net" and cls.batched is False
    assert set(REGISTRY) == {"bev", "csv", "oracle", "ccvpe", "slice-loc", "bev-net"}


def test_unknown_names_and_settings_are_errors():
    with pytest.raises(SlicecliError, match="unknown estimator 'bevv'; known: bev, bev-net, ccvpe, csv, oracle, slice-loc"):
        get_estimator("bevv")
    with pytest.raises(SlicecliError, match="unknown csv estimator setting\\(s\\) paht; known: path"):
        get_estimator("csv", {"paht": "x.csv"})
