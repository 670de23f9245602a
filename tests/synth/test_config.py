import pytest

from slicecli.errors import SlicecliError
from slicecli.synth.config import DIFFICULTY_PRESETS, SIZE_PRESETS, make_config


def test_presets_merge_in_order():
    c = make_config("sample", "hard", {"panos_per_city": 3})
    assert c.tile_size_px == SIZE_PRESETS["sample"]["tile_size_px"]
    assert c.repetition == DIFFICULTY_PRESETS["hard"]["repetition"]
    assert c.panos_per_city == 3
    assert (c.preset, c.difficulty) == ("sample", "hard")
    # VIGOR-like tile footprint: ~70 m for every size preset.
    for p in SIZE_PRESETS:
        cc = make_config(p)
        assert 60 <= cc.tile_size_px * cc.meters_per_pixel <= 80


@pytest.mark.parametrize("over, msg", [
    ({"panos_per_citty": 3}, "unknown synth parameter 'panos_per_citty'"),
    ({"season": "spring"}, "season must be one of"),
    ({"block_size_m": [50]}, "must be a [min, max] pair"),
    ({"pano_width": 1000}, "twice pano_height"),
    ({"world_size_m": 100.0}, "at least 2.5 tile spans"),
    ({"cities": ["A", "A"]}, "distinct"),
])
def test_bad_parameters_are_errors(over, msg):
    with pytest.raises(SlicecliError, match=None) as ei:
        make_config("small", "medium", over, source="conf.json")
    assert msg in str(ei.value)
    assert str(ei.value).startswith("conf.json")


def test_unknown_preset():
    with pytest.raises(SlicecliError, match="unknown preset"):
        make_config("huge")
