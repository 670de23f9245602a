"""Retrieval: rank the aerial tiles of a city for every panorama (the ``retrieve`` stage) and
the learned retrieval encoder (``slicecli train retrieval``).

Rooms:

* :mod:`.stage` -- the stage: :class:`RetrieveConf`, :func:`retrieve` (in memory), :func:`main`
  (conf, dataset root, city, split, ``RET.csv``) -> path of ``RET.csv``;
* :mod:`.outputs` -- ``RET.csv`` / ``RET.queries.csv`` / ``RET.metrics.json``: writing, reading back;
* :mod:`.encoders` -- the encoder registry (``--encoder``) and the encoders;
* :mod:`.index` (FAISS, sidecar, chunked search), :mod:`.metrics` (R@k, chunked positive ranks),
  :mod:`.gps` (GPS fixes, reject / restrict), :mod:`.parallel` (encoding on an executor),
  :mod:`.simulate` (synthetic embeddings);
* :mod:`.imageio` -- image reading / resizing shared by the encoders and the trainer;
* :mod:`.net` -- the learned retrieval network and its settings; :mod:`.train` -- its trainer.
"""

from slicecli.retrieval.outputs import output_paths, read_retrieval, write_outputs
from slicecli.retrieval.stage import Database, RetrieveConf, RetrieveResult, load_database, main, retrieve

__all__ = ["RetrieveConf", "RetrieveResult", "Database", "retrieve", "main", "write_outputs", "output_paths",
           "load_database", "read_retrieval"]
