"""The committed sample dataset is complete, readable, small, and what the generator writes."""
import hashlib
import json
from pathlib import Path

import pytest

from slicecli import synth
from slicecli.datasets.vigor import read_satellite_list, read_split
from slicecli.synth.config import make_config

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"


def test_sample_is_complete_and_small():
    total = sum(p.stat().st_size for p in SAMPLE.rglob("*") if p.is_file())
    assert total <= 15 * 2 ** 20
    for city in ("SynthA", "SynthB"):
        meta = json.loads((SAMPLE / city / "meta.json").read_text())
        assert meta["preset"] == "sample" and meta["seed"] == 0
        sp = read_split(SAMPLE, city, "cross_area")
        assert len(sp) == meta["n_panoramas"] == 24
        assert all(q.depth_path is not None and q.depth_path.exists() for q in sp)
        assert len(read_satellite_list(SAMPLE, city)) == meta["n_tiles"] == 144
        n = len(read_split(SAMPLE, city, "same_area_train")) + len(read_split(SAMPLE, city, "same_area_test"))
        assert n == 24


@pytest.mark.slow
def test_sample_regenerates_byte_identical(tmp_path):
    synth.main(make_config("sample", "medium", {"seed": 0}), tmp_path, progress=False)

    def digest(root):
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in root.rglob("*") if p.is_file() and p.name != "README.md"}

    assert digest(tmp_path) == digest(SAMPLE)
