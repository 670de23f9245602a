"""Stage: localize from images (``localize --root``): (panorama, tile) pairs -> slice poses ->
OSA-CVL -> LOC.csv.

For every pair a worker (:mod:`slicecli.localize.worker`) reads the panorama and the tile,
applies the orientation noise, cuts the slices and estimates every slice's pose with the chosen
estimator (and the single-shot baseline's pose); the driver here journals each record keyed by
(query_id, ref_id) (:mod:`slicecli.localize.journal`). OSA-CVL then runs over all journaled
pairs, and the outputs are written together (:mod:`slicecli.localize.outputs`: LOC.csv,
LOC.slices.csv, LOC.poses.csv, LOC.single.csv, LOC.meta.json; LOC.journal.jsonl holds the
records, ``--resume`` skips the pairs already there).

A run interrupted at any moment resumes from the journal without losing or duplicating pairs:
each record is one JSON line written and flushed whole; a torn last line is discarded.
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

from slicecli.errors import SlicecliError
from slicecli.localize.conf import ImageLocalizeConf, output_paths
from slicecli.localize.journal import JournalWriter, settings_line
from slicecli.localize.outputs import RunOutputs, write_outputs
from slicecli.localize.pairs import default_pairs, read_pairs
from slicecli.localize.worker import init_worker, make_task, process_batch


def main(conf, root, city, split, out, *, pairs=None, topk=None, progress=True) -> Path:
    """Localize the pairs of ``split`` (default: each query with its positive tile); returns
    the path of LOC.csv. See the module docstring for every file written."""
    return run(conf, root, city, split, out, pairs=pairs, topk=topk, progress=progress)["loc"]


def run(conf, root, city, split, out, *, pairs=None, topk=None, progress=True, console=None):
    """:func:`main` with every output path, the summary and the skipped pairs. One run at a
    time per output: a second one (on the same journal) refuses while the first lives."""
    from slicecli.atomic import output_lock

    lock = output_paths(out)["loc"]
    with output_lock(lock.with_name(lock.stem + ".lock"), "localize"):
        return _run(conf, root, city, split, out, pairs=pairs, topk=topk, progress=progress, console=console)


def _run(conf, root, city, split, out, *, pairs=None, topk=None, progress=True, console=None):
    from slicecli.datasets import read_split

    conf = conf if isinstance(conf, ImageLocalizeConf) else ImageLocalizeConf.from_dict(conf)
    paths = output_paths(out)
    t_start = time.perf_counter()
    sp = read_split(root, city, split, skip_bad=conf.skip_bad, layout=conf.layout)
    info = sp.info
    cam_h = conf.camera_height_m or float((info.meta or {}).get("camera_height_m", 2.5))
    skipped = [f"{sp.path}, line {ln}: {why}" for ln, why in sp.skipped]
    if pairs:
        plist, sk = read_pairs(pairs, sp, topk=topk, skip_bad=conf.skip_bad)
        skipped += sk
    else:
        plist = default_pairs(sp)
    if conf.limit:
        plist = plist[: conf.limit]
    keys = [(p.query.query_id, p.ref_id) for p in plist]
    if len(set(keys)) != len(keys):
        seen = set()
        dup = next(k for k in keys if k in seen or seen.add(k))
        raise SlicecliError(f"pair ({dup[0]}, {dup[1]}) is listed twice", path=pairs)

    paths["journal"].parent.mkdir(parents=True, exist_ok=True)
    journal = JournalWriter(paths["journal"], settings_line(conf, root, city, split), conf.resume)
    ex = conf.execution
    todo = [p for p, k in zip(plist, keys) if k not in journal.index]
    errors = []
    stats = {}
    with journal:
        for rec in _map(_Chunks(todo, plan_chunks(conf, todo), info, cam_h), conf.to_dict(), info, ex, progress,
                        console, stats):
            if "error" in rec:
                if not conf.skip_bad:
                    raise SlicecliError(rec["error"])
                errors.append(rec["error"])
                continue
            journal.append(rec)
    index = journal.index
    keys = [k for k in keys if k in index]
    if not keys:
        raise SlicecliError("no pair could be localized" + (f" (first error: {errors[0]})" if errors else ""))
    summary = write_outputs(RunOutputs(paths["journal"], index, keys, conf, sp, paths,
                                       {"root": root, "city": city, "split": split, "pairs": pairs},
                                       skipped + errors, time.perf_counter() - t_start, {**ex.to_dict(), **stats}))
    return {**paths, "summary": summary, "skipped": skipped + errors}


#: pairs per chunk of whole queries (estimators that group by query, no ``--batch``): room for
#: a few top-5 queries that share tiles per worker call, and at least
#: :data:`QUERY_CHUNK_QUERIES` queries of the most candidates
QUERY_CHUNK_PAIRS = 32
#: queries a chunk can hold at least: a top-20 query's tiles are mostly its own (city 7301:
#: 2000 pairs, 1288 tiles), so one query a chunk decoded every tile of every pair, three packed
#: by shared tiles 14 % fewer (1722). Not more: fewer, larger chunks balance worse on the workers
QUERY_CHUNK_QUERIES = 3


def plan_chunks(conf, todo) -> list:
    """The pairs ``todo`` as chunks of indices, one chunk per worker call. ``--batch`` pairs
    each, else the estimator's :meth:`~slicecli.estimators.base.Estimator.pairs_per_call` (a
    batching estimator runs them in one forward pass; the others one by one, and a chunk then
    only saves round trips to a Ray actor). An estimator that groups by query gets its pairs
    ordered by query and packed by shared tiles (:func:`~slicecli.localize.pairs.query_chunks`):
    without ``--batch`` whole queries, up to :data:`QUERY_CHUNK_PAIRS` pairs a chunk (or
    :data:`QUERY_CHUNK_QUERIES` of the largest queries, if more). Chunks
    change where and when a pair runs, never its record."""
    from slicecli.estimators import estimator_class
    from slicecli.localize.pairs import query_chunks

    cls = estimator_class(conf.estimator)
    size = max(1, conf.batch or cls.pairs_per_call(dict(conf.estimator_conf or {})))
    if not cls.groups_by_query:
        return [list(range(i, min(i + size, len(todo)))) for i in range(0, len(todo), size)]
    keys = [(p.query.query_id, p.ref_id) for p in todo]
    if not conf.batch:
        most = max(Counter(q for q, _ in keys).values(), default=0)
        return query_chunks(keys, max(size, QUERY_CHUNK_PAIRS, QUERY_CHUNK_QUERIES * most))
    flat = [i for c in query_chunks(keys, QUERY_CHUNK_PAIRS) for i in c]
    return [flat[i:i + size] for i in range(0, len(flat), size)]


class _Chunks:
    """The chunks of pairs still to run (lists of indices into ``pairs``), as task dicts built
    when a worker asks for one (the whole list of task dicts would grow with the number of pairs)."""

    def __init__(self, pairs, chunks, info, cam_h):
        self.pairs, self.chunks, self.info, self.cam_h = pairs, chunks, info, cam_h

    def __len__(self):
        return len(self.chunks)

    def __getitem__(self, i):
        if not 0 <= i < len(self):
            raise IndexError(i)
        return [make_task(self.pairs[j], self.info, self.cam_h) for j in self.chunks[i]]

    def pairs_in(self, i) -> int:
        return len(self.chunks[i])


def _map(chunks, conf_d, info, ex, progress, console, stats):
    """Records of ``chunks`` as they finish (any order with several workers), run by the
    executor ``ex`` (:mod:`slicecli.execution`); one progress bar here, on the driver."""
    from slicecli.execution import map_chunks

    if not len(chunks):
        return
    bar = None
    if progress:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        bar = Progress(TextColumn("localizing" + (f" ({ex.executor}, {ex.workers} workers)" if ex.workers > 1 or
                                                   ex.executor != "local" else "")),
                       BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                       console=console or Console(stderr=True), transient=False)
    it = map_chunks(ex, init_worker, (conf_d, info), process_batch, chunks, stats)
    try:
        if bar:
            bar.start()
            task = bar.add_task("", total=len(chunks.pairs))
        for _, recs in it:
            for rec in recs:
                if bar:
                    bar.advance(task)
                yield rec
    finally:
        if bar:
            bar.stop()
        close = getattr(it, "close", None)
        if close:
            close()  # a pool or Ray actors are released at once, not when garbage-collected
