"""ImageLocalizeConf: nested confs behind one flat table of settings (recipes, CLI, meta.json,
stage names), both ways."""

import json

import pytest

from slicecli.errors import SlicecliError
from slicecli.execution import ExecConf
from slicecli.localize.conf import FLAT_KEYS, OPTIONAL_KEYS, ImageLocalizeConf
from slicecli.localize.poses import LocalizeConf
from slicecli.slicing import SliceConf

# the flat settings in the order LOC.meta.json and the stage records of `slicecli run` have had
# since before the confs were nested (byte-identical outputs depend on it)
FLAT_ORDER = ["estimator", "estimator_conf", "slices", "hfov", "vfov", "pitch", "slice_size", "scene_window_m",
              "rotation_noise", "heading_margin", "seed", "single_shot", "camera_height_m", "workers", "executor",
              "ray_address", "gpus_per_worker", "batch", "skip_bad", "resume", "tau", "filter", "null",
              "heading_from", "rerank", "limit", "layout"]


def test_flat_settings_land_in_the_nested_confs_and_come_back_in_order():
    flat = {"estimator": "oracle", "estimator_conf": {"range_m": 25}, "slices": 8, "hfov": 80.0, "vfov": 70.0,
            "pitch": 20.0, "slice_size": 256, "scene_window_m": None, "rotation_noise": 30.0, "heading_margin": 2.0,
            "seed": 4, "single_shot": False, "camera_height_m": 2.0, "workers": 3, "executor": "ray",
            "ray_address": "auto", "gpus_per_worker": 0.5, "batch": 2, "skip_bad": True, "resume": True,
            "tau": -1.5, "filter": True, "null": "null.json", "heading_from": "inliers", "rerank": True,
            "limit": 7, "layout": "dress-d"}
    conf = ImageLocalizeConf.from_dict(flat)
    assert conf.slicing == SliceConf(n=8, hfov=80.0, vfov=70.0, pitch=20.0, size=256, window_m=None)
    assert conf.execution == ExecConf(executor="ray", workers=3, address="auto", gpus_per_worker=0.5)
    assert conf.osa == LocalizeConf(tau=-1.5, filter=True, null="null.json", heading_from="inliers")
    assert (conf.estimator, conf.seed, conf.batch, conf.limit, conf.layout) == ("oracle", 4, 2, 7, "dress-d")
    out = conf.to_dict()
    # the optional (re-ranking) settings come last and only when set
    assert list(out) == FLAT_ORDER == [k for k in FLAT_KEYS if k not in OPTIONAL_KEYS]
    assert list(FLAT_KEYS) == FLAT_ORDER + list(OPTIONAL_KEYS)
    assert out == flat
    assert ImageLocalizeConf.from_dict(out) == conf
    # the defaults serialise as the flat conf's defaults did
    assert json.dumps(ImageLocalizeConf().to_dict()) == json.dumps(
        {"estimator": "bev", "estimator_conf": {}, "slices": 12, "hfov": 90.0, "vfov": 90.0, "pitch": 30.0,
         "slice_size": 512, "scene_window_m": 20.0, "rotation_noise": 45.0, "heading_margin": 5.0, "seed": 0,
         "single_shot": True, "camera_height_m": None, "workers": 1, "executor": "local", "ray_address": None,
         "gpus_per_worker": 0.0, "batch": None, "skip_bad": False, "resume": False, "tau": 0.0, "filter": False,
         "null": None, "heading_from": "all", "rerank": False, "limit": None, "layout": None})


def test_replace_changes_one_flat_setting_and_copies_the_rest():
    base = ImageLocalizeConf.from_dict({"slices": 12, "estimator_conf": {"k": [1]}, "tau": -1.0})
    new = base.replace(slices=6)
    assert new.slicing.n == 6 and base.slicing.n == 12
    assert new.osa.tau == -1.0 and new.estimator_conf == {"k": [1]}
    new.estimator_conf["k"].append(2)
    assert base.estimator_conf == {"k": [1]}  # a copy, not shared


@pytest.mark.parametrize("flat, message", [
    ({"slicez": 12}, "unknown localize setting(s) slicez; known: batch, "),
    ({"n": 12}, "unknown localize setting(s) n"),  # nested names are not settings
    ({"address": "auto"}, "unknown localize setting(s) address"),
    ({"slices": "twelve"}, "localize setting slices: expected int, got 'twelve'"),
    ({"ray_address": 3, "executor": "ray"}, "localize setting ray_address: expected str or none, got 3"),
    ({"tau": "low"}, "localize setting tau: expected float, got 'low'"),
    ({"slices": 2}, "slicing: n must be >= 3"),
    ({"ray_address": "auto"}, "address and gpus_per_worker need the ray executor"),
])
def test_bad_flat_settings_are_named(flat, message):
    with pytest.raises(SlicecliError) as exc:
        ImageLocalizeConf.from_dict(flat)
    assert message in str(exc.value)


def test_rerank_settings_are_written_only_when_set_and_checked():
    """rerank_model / rerank_mode / min_posterior appear in the flat settings (LOC.meta.json,
    stage names) only when set, after the others, and a model implies rerank; a wrong mode, a
    posterior mode without a model or a threshold outside 0..1 is a one-line error."""
    conf = ImageLocalizeConf.from_dict({"rerank_model": "m.json", "min_posterior": 0.7})
    assert conf.rerank and conf.rerank_rule == "posterior"
    out = conf.to_dict()
    assert list(out)[-2:] == ["rerank_model", "min_posterior"] and "rerank_mode" not in out
    assert ImageLocalizeConf.from_dict(out) == conf
    assert ImageLocalizeConf.from_dict({"rerank": True}).rerank_rule == "nfa"
    assert ImageLocalizeConf.from_dict({"rerank_model": "m.json", "rerank_mode": "nfa"}).rerank_rule == "nfa"
    for bad, msg in (({"rerank_mode": "best"}, "rerank_mode"), ({"rerank_mode": "posterior"}, "needs rerank_model"),
                     ({"rerank_model": "m.json", "min_posterior": 1.5}, "min_posterior")):
        with pytest.raises(SlicecliError, match=msg):
            ImageLocalizeConf.from_dict(bad)
