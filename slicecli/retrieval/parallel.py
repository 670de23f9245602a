"""Retrieval's image encoding on an executor (:mod:`slicecli.execution`): tiles and panoramas
in chunks on workers that each build the encoder once; the driver puts the rows back in order
(the FAISS index is built and searched on the driver, as without workers).

A chunk is a whole number of the encoder's own batches, so a batching network sees exactly the
batches it would see in one process.
"""

from __future__ import annotations

import numpy as np

#: Images per chunk handed to a worker (rounded up to a multiple of the encoder's batch).
CHUNK_IMAGES = 256


def init_encoder(name, weights, context: dict, options: dict):
    """Worker state: the encoder, built as the driver built it, without progress bars."""
    from slicecli.retrieval.encoders import EncoderContext, make_encoder

    return make_encoder(name, weights=weights, context=EncoderContext(**context), options=options, progress=False)


def encode_chunk(enc, job):
    """``job`` = (kind "tiles" | "queries", paths, ids) -> (n, dim) float32 rows."""
    kind, paths, ids = job
    return (enc.encode_tiles if kind == "tiles" else enc.encode_queries)(paths, ids)


def encode(ex, enc, conf, context, kind: str, paths, ids, stats: dict, progress: bool = True) -> np.ndarray:
    """(N, dim) float32 embeddings of ``paths`` (``kind`` tiles | queries) computed by ``ex``'s
    workers; ``enc`` is the driver's encoder (for its dim and batch size), ``conf`` the
    RetrieveConf that built it, ``context`` its EncoderContext."""
    from dataclasses import asdict

    from slicecli.execution import map_chunks
    from slicecli.retrieval.imageio import progress_bar

    paths, ids = [str(p) for p in paths], list(ids)
    b = max(1, int(getattr(enc, "batch_size", 1) or 1))
    size = max(b, -(-CHUNK_IMAGES // b) * b)
    jobs = [(kind, paths[a:a + size], ids[a:a + size]) for a in range(0, len(paths), size)]
    out = np.empty((len(paths), int(enc.dim)), np.float32)
    init_args = (conf.encoder, conf.weights, asdict(context), dict(conf.encoder_opts))
    with progress_bar(f"{enc.name}: {kind} ({ex.executor}, {ex.workers} workers)", len(paths), progress) as adv:
        for i, rows in map_chunks(ex, init_encoder, init_args, encode_chunk, jobs, stats):
            rows = np.asarray(rows, np.float32)
            if rows.shape != (len(jobs[i][1]), out.shape[1]):
                from slicecli.errors import SlicecliError

                raise SlicecliError(f"encoder {enc.name} returned {kind} embeddings of shape {rows.shape} for a chunk "
                                    f"of {len(jobs[i][1])}")
            out[i * size:i * size + len(rows)] = rows
            adv(len(rows))
    return out
