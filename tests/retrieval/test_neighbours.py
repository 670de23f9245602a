"""The grid-neighbour lift of retrieval scores (slicecli.retrieval.neighbours): the neighbours of
a regular grid, the lift's closed form, and the search and ranks that use it."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from slicecli.errors import SlicecliError
from slicecli.geo import local_to_latlon
from slicecli.retrieval import RetrieveConf, main
from slicecli.retrieval.gps import restricted_search
from slicecli.retrieval.metrics import metrics_from_scores, positive_ranks
from slicecli.retrieval.neighbours import grid_neighbours, lift

LAT0, LON0 = 40.0, -75.0


def _grid(rows, cols, step_m=35.2):
    """Tile centres (lat, lon) of a rows x cols grid, row-major, ``step_m`` apart (north up)."""
    i, j = np.divmod(np.arange(rows * cols), cols)
    return local_to_latlon(j * step_m, -i * step_m, np.full(rows * cols, LAT0), np.full(rows * cols, LON0))


def test_a_regular_grid_gives_each_tile_its_eight_neighbours():
    """Interior tiles have the 8 around them, edges 5, corners 3: otherwise the lift would read
    tiles two steps away, or miss the semi-positives it is for."""
    lat, lon = _grid(4, 5)
    nb = grid_neighbours(lat, lon)
    assert nb.shape == (20, 8)

    def expect(t):
        i, j = divmod(t, 5)
        return sorted(a * 5 + b for a in range(i - 1, i + 2) for b in range(j - 1, j + 2)
                      if (a, b) != (i, j) and 0 <= a < 4 and 0 <= b < 5)

    for t in range(20):
        assert sorted(nb[t][nb[t] >= 0].tolist()) == expect(t), t
    assert (nb[6] >= 0).sum() == 8 and (nb[7] >= 0).sum() == 8 and (nb[0] >= 0).sum() == 3 and (nb[2] >= 0).sum() == 5
    assert (grid_neighbours(lat[:1], lon[:1]) == -1).all()


def test_the_lift_in_closed_form():
    """(s + w * mean of the top best neighbour scores) / (1 + w), in exact binary fractions; a
    tile without neighbours keeps its own score, one with fewer than ``top`` averages those."""
    s = np.array([[0.5, 0.25, 1.0, 0.75]], np.float32)
    nb = np.array([[1, 2, 3] + [-1] * 5,  # tile 0: neighbours 1, 2, 3 -> best two 1.0, 0.75
                   [0] + [-1] * 7,  # tile 1: one neighbour (0.5)
                   [-1] * 8,  # tile 2: none
                   [0, 1] + [-1] * 6])  # tile 3: 0.5, 0.25
    got = lift(s, nb, weight=1.0, top=2)
    want = np.array([[(0.5 + 0.875) / 2, (0.25 + 0.5) / 2, 1.0, (0.75 + 0.375) / 2]], np.float32)
    assert got.dtype == np.float32 and np.array_equal(got, want)
    assert np.array_equal(lift(s, nb, weight=0.0, top=2), s)  # weight 0: the plain score
    assert np.array_equal(lift(s, nb, weight=1.0, top=1)[0, :2], [(0.5 + 1.0) / 2, (0.25 + 0.5) / 2])


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31 - 1), top=st.integers(1, 8), split=st.integers(1, 5))
def test_the_lift_is_per_row_and_follows_the_tiles(seed, top, split):
    """Rows are independent (so no chunking of the queries changes a score) and relabelling the
    tiles relabels the result: the lift reads the grid, not the order of the tile list."""
    rng = np.random.default_rng(seed)
    lat, lon = _grid(3, 4)
    nb = grid_neighbours(lat, lon)
    s = rng.normal(size=(6, 12)).astype(np.float32)
    full = lift(s, nb, weight=0.25, top=top)
    parts = np.concatenate([lift(p, nb, weight=0.25, top=top) for p in np.array_split(s, split)])
    assert np.array_equal(full, parts)
    perm = rng.permutation(12)
    inv = np.argsort(perm)
    nb_p = np.where(nb[perm] >= 0, inv[np.maximum(nb[perm], 0)], -1)
    assert np.array_equal(lift(s[:, perm], nb_p, weight=0.25, top=top), full[:, perm])


def test_search_and_ranks_use_the_lifted_scores():
    """The exact search and the positive ranks of a transform equal the brute force over the
    whole lifted matrix: R@k and RET.csv must rank by the same scores."""
    rng = np.random.default_rng(3)
    lat, lon = _grid(4, 4)
    nb = grid_neighbours(lat, lon)
    t = rng.normal(size=(16, 8)).astype(np.float32)
    q = rng.normal(size=(7, 8)).astype(np.float32)

    def tr(s):
        return lift(s, nb, weight=0.5, top=3)

    def lifted(chunk):  # the float32 product of each chunk, as the search forms it (BLAS blocks by rows)
        return np.concatenate([tr(q[a:a + chunk] @ t.T) for a in range(0, len(q), chunk)])

    full = lifted(2)
    scores, ids = restricted_search(q, t, 5, None, chunk=2, transform=tr)
    for r in range(7):
        order = np.lexsort((np.arange(16), -full[r]))[:5]
        assert ids[r].tolist() == order.tolist() and np.array_equal(scores[r], full[r, order])
    pos = rng.integers(0, 16, 7)
    semi = np.stack([nb[p][:3] for p in pos])
    rank, hit = positive_ranks(q, t, pos, semi, chunk=3, transform=tr)
    full = lifted(3)
    above = full > full[np.arange(7), pos][:, None]
    assert rank.tolist() == above.sum(axis=1).tolist()
    for r in range(7):
        above[r, [j for j in semi[r] if j >= 0 and j != pos[r]]] = False
    assert hit.tolist() == above.sum(axis=1).tolist()
    assert metrics_from_scores(full, pos, semi)["R@1"] == 100.0 * np.mean(rank == 0)


def test_the_stage_lifts_and_records_it(tiny_vigor, tmp_path):
    """retrieve with neighbour_weight: RET.csv's scores are the lifted ones, the metrics say the
    setting; weight 0 is the plain search to the byte."""
    import json

    tv = tiny_vigor
    base = {"encoder": "polar", "topk": 16, "progress": False}
    a = main(base, tv["root"], "Tiny", "same_area_test", tmp_path / "a.csv")
    b = main({**base, "neighbour_weight": 0.0}, tv["root"], "Tiny", "same_area_test", tmp_path / "b.csv")
    assert a.read_bytes() == b.read_bytes()
    c = main({**base, "neighbour_weight": 0.5, "neighbour_top": 3}, tv["root"], "Tiny", "same_area_test",
             tmp_path / "c.csv")
    m = json.loads((tmp_path / "c.metrics.json").read_text())
    assert m["neighbour_weight"] == 0.5 and m["neighbour_top"] == 3
    assert c.read_bytes() != a.read_bytes()


def test_the_command_says_it_lifted(tiny_vigor, tmp_path, capsys):
    from _helpers import run_cli

    tv = tiny_vigor
    code, _, err = run_cli(capsys, "retrieve", "--root", tv["root"], "--city", "Tiny", "--topk", "4",
                           "--neighbour-weight", "0.25", "--out", tmp_path / "RET.csv", "--no-progress")
    assert code == 0, err
    assert "scores lifted by the best 2 grid neighbours (weight 0.25)" in err
    code, _, err = run_cli(capsys, "retrieve", "--root", tv["root"], "--city", "Tiny", "--neighbour-top", "9",
                           "--out", tmp_path / "R2.csv", "--no-progress")
    assert code == 2 and err.count("\n") == 1 and "neighbour_top must be in 1..8" in err


@pytest.mark.parametrize("conf, msg", [
    ({"neighbour_weight": -0.1}, "neighbour_weight must be a number >= 0"),
    ({"neighbour_weight": float("nan")}, "neighbour_weight must be a number >= 0"),
    ({"neighbour_top": 0}, r"neighbour_top must be in 1\.\.8"),
    ({"neighbour_top": 9}, r"neighbour_top must be in 1\.\.8"),
    ({"neighbour_weight": 0.25, "index_type": "hnsw"}, "neighbour_weight needs index_type flat"),
])
def test_bad_neighbour_settings_are_one_line_errors(conf, msg):
    with pytest.raises(SlicecliError, match=msg):
        RetrieveConf.from_dict(conf)
