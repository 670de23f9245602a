"""(query, reference) pairs: the make-pairs stage (:func:`main`) and the pairs file that
``localize --pairs`` reads (:func:`read_pairs`, :class:`Pair`).

Stage make-pairs -- (query, reference) pair lists for the localization studies.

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
import math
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
    """Pairs for a parsed split (``slicecli.datasets.types.Split``) and the city's tile names.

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
    from slicecli.datasets import get_layout, read_split, tile_ids

    sp = read_split(root, city, split, check_images=False)
    tiles = list(tile_ids(root, city)[0]) if mode == "random" else []
    rows = make_pairs(sp, tiles, mode=mode, seed=seed)
    layout = get_layout(sp.info.layout)
    for qid, rid, pos in rows:
        if not pos and not layout.tile_path(sp.info, rid).exists():
            raise SlicecliError(f"tile {rid!r} drawn for query {qid} is listed in satellite_list.txt but "
                                f"missing ({layout.tile_path(sp.info, rid)})")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["query_id", "ref_id", "rank"])
    for qid, rid, _ in rows:
        w.writerow([qid, rid, 1])
    with atomic_open(out, "w", encoding="utf-8", newline="") as fh:
        fh.write(buf.getvalue())
    return PairsResult(Path(out), len(rows), sum(not p for _, _, p in rows), mode,
                       seed if mode == "random" else None)


# --------------------------------------------------------------------------------------------
# the pairs localize reads
@dataclass
class Pair:
    query: object  # slicecli.datasets.types.Query
    ref_id: str
    tile_path: Path
    rank: int = 1
    retrieval_score: float = math.nan


def default_pairs(split):
    """Each query of ``split`` with its positive tile (rank 1)."""
    return [Pair(q, q.positive.name, q.positive.path) for q in split.queries]


def read_pairs(path, split, *, topk: int | None = None, skip_bad: bool = False):
    """Pairs from a CSV with ``query_id,ref_id`` (+ optional ``rank``, ``score``: a retrieval
    file ``RET.csv`` works as is). ``ref_id`` is a tile file name of the city."""
    from slicecli.formats import read_text_table

    header, rows, lines, hline = read_text_table(path, kind="pairs CSV")
    for c in ("query_id", "ref_id"):
        if c not in header:
            raise SlicecliError(f"missing column {c} (need query_id,ref_id[,rank,score])", path=path, line=hline)
    col = {c: header.index(c) for c in header}
    from slicecli.datasets import get_layout

    by_id = {q.query_id: q for q in split.queries}
    layout = get_layout(split.info.layout)
    pairs, skipped = [], []
    for rec, line in zip(rows, lines):
        try:
            if len(rec) != len(header):
                raise SlicecliError(f"expected {len(header)} fields, got {len(rec)}", path=path, line=line)
            qid, rid = rec[col["query_id"]], rec[col["ref_id"]]
            rank = int(rec[col["rank"]]) if "rank" in col else 1
            score = float(rec[col["score"]]) if "score" in col else math.nan
            if topk is not None and rank > topk:
                continue
            if qid not in by_id:
                raise SlicecliError(f"unknown query id {qid!r} (not in {split.path.name})", path=path, line=line)
            tp = layout.tile_path(split.info, rid)
            if not rid or not tp.exists():
                raise SlicecliError(f"unknown tile {rid!r} (no {tp})", path=path, line=line)
        except (SlicecliError, ValueError) as exc:
            err = exc if isinstance(exc, SlicecliError) else SlicecliError(f"bad number ({exc})", path=path, line=line)
            if not skip_bad:
                raise err from None
            skipped.append(str(err))
            continue
        pairs.append(Pair(by_id[qid], rid, tp, rank, score))
    if not pairs:
        raise SlicecliError("no pairs to localize", path=path)
    return pairs, skipped


def query_chunks(keys, max_pairs: int) -> list:
    """Chunks of whole queries for an estimator that shares a query's work between its pairs
    (:attr:`slicecli.estimators.base.Estimator.groups_by_query`), packed so that queries with
    tiles in common land in the same chunk (a worker's tile cache then hits).

    keys: ``(query_id, ref_id)`` per pair. Returns lists of pair indices: each query's pairs in
    one chunk, in their order; a chunk grows from the first query not yet placed (the pairs'
    order) by the unplaced query that shares the most tiles with the chunk's tiles (ties: the
    earlier), while the chunk stays within ``max_pairs`` pairs (a query with more is a chunk of
    its own). Every index appears once; the same keys give the same chunks.
    """
    from collections import Counter

    pairs_of, order = {}, {}
    for i, (qid, _) in enumerate(keys):
        if qid not in pairs_of:
            pairs_of[qid], order[qid] = [], len(order)
        pairs_of[qid].append(i)
    queries_of = {}
    for qid, idx in pairs_of.items():
        for rid in dict.fromkeys(keys[i][1] for i in idx):
            queries_of.setdefault(rid, []).append(qid)
    placed, chunks = set(), []
    for qid in pairs_of:
        if qid in placed:
            continue
        placed.add(qid)
        chunk, tiles = list(pairs_of[qid]), {keys[i][1] for i in pairs_of[qid]}
        while len(chunk) < max_pairs:
            shared = Counter(q for t in tiles for q in queries_of[t] if q not in placed)
            fits = [q for q in shared if len(chunk) + len(pairs_of[q]) <= max_pairs]
            if not fits:
                break
            best = max(fits, key=lambda q: (shared[q], -order[q]))
            placed.add(best)
            chunk += pairs_of[best]
            tiles.update(keys[i][1] for i in pairs_of[best])
        chunks.append(chunk)
    return chunks
