"""localize with an estimator that groups by query (bev): chunks of whole queries packed by
shared tiles on two worker processes write the rows of one pair per chunk in one process, byte
for byte, on pairs with several candidates per query and a tile that several queries share."""

import json
from pathlib import Path

from slicecli.datasets import read_split
from slicecli.localize import ImageLocalizeConf, run

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"
CITY = "SynthB"
TABLES = (".csv", ".slices.csv", ".poses.csv", ".single.csv")


def shared_tile_pairs(path, queries=6):
    """Each of the first ``queries`` queries with its positive, query 0's positive (a tile of
    every query) and the next query's positive, ranks 1-3."""
    qs = read_split(SAMPLE, CITY, "same_area_test").queries[:queries]
    rows = ["query_id,ref_id,rank"]
    for j, q in enumerate(qs):
        refs = dict.fromkeys([q.positive.name, qs[0].positive.name, qs[(j + 1) % len(qs)].positive.name])
        rows += [f"{q.query_id},{r},{k + 1}" for k, r in enumerate(refs)]
    path.write_text("\n".join(rows) + "\n")
    return path


def same_tables(a, b):
    for e in TABLES:
        assert Path(str(a)[:-4] + e).read_bytes() == Path(str(b)[:-4] + e).read_bytes(), e


def test_grouped_chunks_on_two_workers_write_the_pair_by_pair_rows(tmp_path):
    pairs = shared_tile_pairs(tmp_path / "pairs.csv")
    one = run(ImageLocalizeConf.from_dict(dict(estimator="bev", batch=1)), SAMPLE, CITY, "same_area_test",
              tmp_path / "one" / "loc.csv", pairs=pairs, progress=False)
    two = run(ImageLocalizeConf.from_dict(dict(estimator="bev", workers=2)), SAMPLE, CITY, "same_area_test",
              tmp_path / "two" / "loc.csv", pairs=pairs, progress=False)
    same_tables(one["loc"], two["loc"])
    assert json.loads(two["meta"].read_text())["execution"]["workers"] == 2
