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
  dies is retried on a live actor (``retries`` times; the dead one is replaced), nothing lost or
  duplicated, since only results that came back are handed to the stage. Without ``address`` a
  local Ray with ``workers`` CPUs is started for the run on loopback and shut down; with one (``auto`` or ``HOST:PORT``) the run joins
  that cluster. Needs the optional extra ``slicecli[ray]``.
"""

from __future__ import annotations

from slicecli.execution.chunks import map_chunks
from slicecli.execution.conf import EXECUTORS, STAGE_SETTINGS, ExecConf

__all__ = ["EXECUTORS", "STAGE_SETTINGS", "ExecConf", "map_chunks"]
