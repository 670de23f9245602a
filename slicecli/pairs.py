"""Stage: make-pairs -- (query, reference) pair lists for the localization studies.

* ``positives``: every query of the split with its positive tile (the localization study).
* ``random``: the paper's random-reference study ("NFA and Reference Validation", 1): a seeded
  half of the queries keeps its positive tile, the other half gets a tile drawn uniformly from
  the city's ``satellite_list.txt`` that is neither its positive nor one of its three
  semi-positives, so the query's scene is (essentially) absent from the reference.

Output: ``query_id,ref_id,rank`` (rank 1), in split order, written atomically; it is a valid
``slicecli localize --pairs`` file. The same ``seed`` gives the same file.

Randomness: one ``numpy.random.default_rng(seed)``; first the wrong half is chosen
(``floor(n/2)`` queries, without replacement), then one wrong tile per chosen query, in split
order. The wrong half has ``n // 2`` queries, the right half ``n - n // 2``.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError

MODES = ("random", "positives")


@dataclass
class PairsResult:
    out: Path
    queries: int
    wrong: int
    mode: str
    seed: int | None


def make_pairs(split, tiles: list, *, mode: str = "random", seed: int = 0):
    """Pairs for a parsed split (``slicecli.datasets.vigor.Split``) and the city's tile names.

    Returns a list of ``(query_id, ref_id, is_positive)`` in split order.
    """
    if mode not in MODES:
        raise SlicecliError(f"unknown pairs mode {mode!r}; choose {' | '.join(MODES)}")
    queries = list(split.queries)
    if not queries:
        raise SlicecliError("the split has no queries", path=split.path)
    if mode == "positives":
        return [(q.query_id, q.positive.name, True) for q in queries]
    rng = np.random.default_rng(seed)
    n = len(queries)
    wrong = np.zeros(n, bool)
    wrong[rng.choice(n, size=n // 2, replace=False)] = True
    tiles = list(dict.fromkeys(tiles))  # unique, in list order (deterministic)
    index = {t: i for i, t in enumerate(tiles)}
    out = []
    for q, w in zip(queries, wrong):
        if not w:
            out.append((q.query_id, q.positive.name, True))
            continue
        banned = {index[t.name] for t in q.tiles if t.name in index}
        n_ok = len(tiles) - len(banned)
        if n_ok <= 0:
            raise SlicecliError(f"no tile other than the positive and semi-positives of query {q.query_id} "
                                f"in satellite_list.txt ({len(tiles)} tiles)")
        # draw the j-th allowed tile without building the allowed list per query
        j = int(rng.integers(n_ok))
        for b in sorted(banned):
            if b <= j:
                j += 1
        out.append((q.query_id, tiles[j], False))
    return out


def main(root, city, split, out, *, mode: str = "random", seed: int = 0) -> PairsResult:
    """Write the pairs CSV ``out`` for ``split`` of ``city``; returns counts."""
    from slicecli.atomic import atomic_open
    from slicecli.datasets import read_split, tile_ids

    sp = read_split(root, city, split, check_images=False)
    tiles = list(tile_ids(root, city)[0]) if mode == "random" else []
    rows = make_pairs(sp, tiles, mode=mode, seed=seed)
    sat = sp.info.tile_dir
    for qid, rid, pos in rows:
        if not pos and not (sat / rid).exists():
            raise SlicecliError(f"tile {rid!r} drawn for query {qid} is listed in satellite_list.txt but "
                                f"missing ({sat / rid})")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["query_id", "ref_id", "rank"])
    for qid, rid, _ in rows:
        w.writerow([qid, rid, 1])
    with atomic_open(out, "w", encoding="utf-8", newline="") as fh:
        fh.write(buf.getvalue())
    return PairsResult(Path(out), len(rows), sum(not p for _, _, p in rows), mode,
                       seed if mode == "random" else None)
