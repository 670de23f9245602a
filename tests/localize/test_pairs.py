"""make-pairs: the random-reference study's pairs and the positives list."""
from pathlib import Path
from types import SimpleNamespace

import pytest
from _helpers import run_cli

from slicecli.datasets.vigor import read_satellite_list, read_split
from slicecli.errors import SlicecliError
from slicecli.localize.pairs import make_pairs

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"


def _read(path):
    lines = path.read_text().splitlines()
    assert lines[0] == "query_id,ref_id,rank"
    return [tuple(l.split(",")) for l in lines[1:]]


@pytest.fixture(scope="module")
def split():
    return read_split(SAMPLE, "SynthB", "same_area_test", check_images=False)


def test_random_pairs_half_wrong_never_positive_or_semi(tmp_path, capsys, split):
    out = tmp_path / "p.csv"
    code, o, e = run_cli(capsys, "make-pairs", "--root", SAMPLE, "--city", "SynthB", "--split", "same_area_test",
                         "--mode", "random", "--seed", "3", "--out", out)
    assert code == 0, e
    rows = _read(out)
    tiles = set(read_satellite_list(SAMPLE, "SynthB"))
    by_id = {q.query_id: q for q in split.queries}
    assert [r[0] for r in rows] == [q.query_id for q in split.queries]  # split order, every query once
    assert all(r[2] == "1" for r in rows)
    wrong = [r for r in rows if r[1] != by_id[r[0]].positive.name]
    assert len(wrong) == len(rows) // 2 == 6
    for qid, rid, _ in wrong:
        assert rid in tiles
        assert rid not in {t.name for t in by_id[qid].tiles}
    assert "6 with a random wrong tile" in o


def test_random_pairs_deterministic_per_seed(split):
    tiles = read_satellite_list(SAMPLE, "SynthB")
    a = make_pairs(split, tiles, mode="random", seed=7)
    assert a == make_pairs(split, tiles, mode="random", seed=7)
    others = [make_pairs(split, tiles, mode="random", seed=s) for s in range(8, 12)]
    assert any(o != a for o in others)


def test_positives_mode(split):
    rows = make_pairs(split, [], mode="positives")
    assert rows == [(q.query_id, q.positive.name, True) for q in split.queries]


def _fake_split(n, tiles_per_query):
    qs = []
    for i in range(n):
        tl = tuple(SimpleNamespace(name=t) for t in tiles_per_query)
        qs.append(SimpleNamespace(query_id=f"q{i}", positive=tl[0], tiles=tl))
    return SimpleNamespace(queries=qs, path=Path("split.txt"))


def test_only_allowed_tile_is_drawn():
    sp = _fake_split(5, ["A", "B", "C", "D"])
    for seed in range(10):
        rows = make_pairs(sp, ["A", "B", "X", "C", "D"], mode="random", seed=seed)
        assert sum(not p for _, _, p in rows) == 2
        assert {r for _, r, p in rows if not p} == {"X"}


def test_no_allowed_tile_is_an_error():
    sp = _fake_split(2, ["A", "B", "C", "D"])
    with pytest.raises(SlicecliError, match="no tile other than"):
        make_pairs(sp, ["A", "B", "C", "D"], mode="random", seed=0)


def test_query_chunks_keep_queries_whole_and_pack_those_sharing_tiles():
    """Closed form: q0 and q2 share t2, q1 and q3 share t4, q4 shares nothing, q5 alone is more
    than a chunk; ties go to the earlier query (q7 and q8 both share t7 with q6: q7 joins it
    when only one fits)."""
    from slicecli.localize.pairs import query_chunks

    keys = [("q0", "t1"), ("q0", "t2"), ("q1", "t3"), ("q1", "t4"), ("q2", "t2"), ("q2", "t5"), ("q3", "t4"),
            ("q4", "t9")] + [("q5", f"u{i}") for i in range(5)] + [("q6", "t7"), ("q7", "t7"), ("q8", "t7")]
    assert query_chunks(keys, 4) == [[0, 1, 4, 5], [2, 3, 6], [7], [8, 9, 10, 11, 12], [13, 14, 15]]
    assert query_chunks(keys, 2) == [[0, 1], [2, 3], [4, 5], [6], [7], [8, 9, 10, 11, 12], [13, 14], [15]]
    # each pair once, whatever the size
    for size in (1, 3, 7, 100):
        assert sorted(i for c in query_chunks(keys, size) for i in c) == list(range(len(keys)))
