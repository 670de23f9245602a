"""Executors: where the heavy per-item work of a stage runs (image localization's pairs,
retrieval's image encoding).

One door, :func:`map_chunks`: a stage hands over a list of chunks, a worker recipe and an
:class:`ExecConf`, and gets ``(chunk index, result)`` back as chunks finish (any order). The
stage itself stays the only reader and writer of files that matter (journal, outputs), so
``--resume``, ``--skip-bad`` and atomic outputs mean the same on every executor.

A worker recipe is two module-level functions (picklable by reference, so they reach a
process pool or a Ray cluster): ``init(*init_args) -> state`` builds the expensive part once
per worker (an estimator with its network, an encoder), ``call(state, chunk) -> result`` does
one chunk.

Executors (:data:`EXECUTORS`):

* ``local`` (:mod:`.local`): ``workers <= 1`` runs in this process; more forks a process pool.
* ``ray`` (:mod:`.ray_actors`): one Ray actor per worker holding the state; a chunk whose actor
  dies is retried on a fresh actor (``retries`` times), nothing lost or duplicated, since only
  results that came back are handed to the stage. Without ``address`` a local Ray with
  ``workers`` CPUs is started and shut down; with one (``auto`` or ``HOST:PORT``) the run joins
  that cluster. Needs the optional extra ``slicecli[ray]``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from slicecli.errors import SlicecliError

EXECUTORS = ("local", "ray")

#: A stage's flat execution settings (the CLI's ``--executor``, ``--workers``, ``--ray-address``,
#: ``--gpus-per-worker``; the ``[localize]`` / ``[retrieve]`` keys of a recipe) -> the
#: :class:`ExecConf` field each one sets. The one place ``ray_address`` meets ``address`` (the
#: name in ExecConf and in a recipe's ``[execution]`` table).
STAGE_SETTINGS = {"executor": "executor", "workers": "workers", "ray_address": "address",
                  "gpus_per_worker": "gpus_per_worker"}


@dataclass
class ExecConf:
    """How a stage's chunks are run.

    executor:        local | ray
    workers:         worker processes (local) or actors (ray); 1 = this process (local)
    address:         ray only: a running cluster to join (``auto`` or ``HOST:PORT``); None = start
                     a local Ray with ``workers`` CPUs for this run
    gpus_per_worker: ray only: GPUs each actor reserves (``num_gpus``; fractions share a GPU)
    retries:         ray only: how often one chunk is retried after its actor died
    """

    executor: str = "local"
    workers: int = 1
    address: str | None = None
    gpus_per_worker: float = 0.0
    retries: int = 3

    def __post_init__(self):
        if self.executor not in EXECUTORS:
            raise SlicecliError(f"unknown executor {self.executor!r}; choose one of {', '.join(EXECUTORS)}")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise SlicecliError(f"workers must be an integer >= 1, got {self.workers!r}")
        if isinstance(self.gpus_per_worker, bool) or not isinstance(self.gpus_per_worker, (int, float)) \
                or not self.gpus_per_worker >= 0:
            raise SlicecliError(f"gpus_per_worker must be a number >= 0, got {self.gpus_per_worker!r}")
        if isinstance(self.retries, bool) or not isinstance(self.retries, int) or self.retries < 0:
            raise SlicecliError(f"retries must be an integer >= 0, got {self.retries!r}")
        if self.executor == "local" and (self.address or self.gpus_per_worker):
            raise SlicecliError("address and gpus_per_worker need the ray executor (--executor ray)")

    @classmethod
    def from_dict(cls, d: dict | None, what: str = "execution") -> "ExecConf":
        from slicecli.config import check_keys

        return cls(**check_keys(cls, d, what))

    @classmethod
    def from_stage_settings(cls, d: dict) -> "ExecConf":
        """The conf of a stage's flat settings ``d`` (names of :data:`STAGE_SETTINGS`; other keys
        are not looked at, missing ones take the defaults)."""
        return cls(**{f: d[k] for k, f in STAGE_SETTINGS.items() if k in d})

    def stage_settings(self) -> dict:
        """The flat settings of :data:`STAGE_SETTINGS` (``ray_address``, not ``address``)."""
        return {k: getattr(self, f) for k, f in STAGE_SETTINGS.items()}

    def to_dict(self) -> dict:
        return asdict(self)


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
