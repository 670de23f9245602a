"""The executors' one door: chunks in, ``(chunk index, result)`` out as they finish."""

from __future__ import annotations

from slicecli.execution.conf import ExecConf


def map_chunks(ex: ExecConf, init, init_args: tuple, call, chunks: list, stats: dict | None = None):
    """An iterator of ``(i, call(state, chunks[i]))`` for every chunk as it finishes, ``state =
    init(*init_args)`` once per worker. ``stats`` (a dict) is filled with what the executor did
    (workers, nodes, retried chunks) for the stage's metadata. In this process (local, one
    worker) ``init`` runs before this returns, so its errors come before any progress display."""
    stats = {} if stats is None else stats
    stats.update(executor=ex.executor, workers=ex.workers)
    if not len(chunks):
        return iter(())
    if ex.executor == "ray":
        from slicecli.execution.ray_actors import map_chunks as run
    else:
        from slicecli.execution.local import map_chunks as run
    return run(ex, init, init_args, call, chunks, stats)
