"""FAISS tile index: build, save with a JSON sidecar, reuse, chunked search.

Embeddings are L2-normalised, so inner product = cosine similarity. Index types:

* ``flat`` (default): exact ``IndexFlatIP``.
* ``ivf``: ``IndexIVFFlat`` (inner product), ``nlist`` = 4 sqrt(M) lists by default, searched
  with ``nprobe`` lists; approximate, for large databases.
* ``hnsw``: ``IndexHNSWFlat`` (inner product, M = 32 links); approximate.

An index saved to ``IDX`` gets a sidecar ``IDX.json``::

    {"format": "slicecli-index 1", "fingerprint": "<encoder fingerprint>", "dim": 1024,
     "index_type": "flat", "n_tiles": M, "tile_ids": ["satellite_...png", ...]}

A later run reuses it only when the encoder fingerprint, dimension, index type and tile list all
match; otherwise it stops with a one-line error naming the file (it never overwrites it).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError

INDEX_FORMAT = "slicecli-index 1"
INDEX_TYPES = ("flat", "ivf", "hnsw")


def _faiss():
    try:
        import faiss
    except ImportError as exc:  # pragma: no cover - a core dependency
        raise SlicecliError(f"faiss is not importable ({exc}); pip install faiss-cpu") from None
    return faiss


def sidecar_path(index_path) -> Path:
    p = Path(index_path)
    return p.with_name(p.name + ".json")


def build_index(t_emb, index_type: str = "flat", *, nlist: int | None = None, nprobe: int = 16,
                hnsw_m: int = 32, ef_search: int = 128):
    """A FAISS inner-product index holding the (M, D) float32 tile embeddings in order."""
    faiss = _faiss()
    t_emb = np.ascontiguousarray(t_emb, dtype=np.float32)
    m, d = t_emb.shape
    if index_type == "flat":
        index = faiss.IndexFlatIP(d)
    elif index_type == "ivf":
        nlist = int(nlist or max(1, min(m // 39 if m >= 39 else 1, round(4 * math.sqrt(m)))))
        quant = faiss.IndexFlatIP(d)
        index = faiss.IndexIVFFlat(quant, d, nlist, faiss.METRIC_INNER_PRODUCT)
        index.train(t_emb)
        index.nprobe = min(nprobe, nlist)
    elif index_type == "hnsw":
        index = faiss.IndexHNSWFlat(d, hnsw_m, faiss.METRIC_INNER_PRODUCT)
        index.hnsw.efSearch = ef_search
    else:
        raise SlicecliError(f"unknown index type {index_type!r}; choose one of {', '.join(INDEX_TYPES)}")
    index.add(t_emb)
    return index


def index_vectors(index) -> np.ndarray:
    """The (M, D) float32 vectors stored in ``index`` (for exact positive ranks)."""
    faiss = _faiss()
    ivf = faiss.try_extract_index_ivf(index) if hasattr(faiss, "try_extract_index_ivf") else None
    if ivf is not None:
        ivf.make_direct_map()
    return index.reconstruct_n(0, index.ntotal).astype(np.float32, copy=False)


def save_index(index, path, *, fingerprint: str, tile_ids, index_type: str) -> Path:
    """Write ``path`` and its sidecar together, atomically."""
    from slicecli.atomic import atomic_group

    faiss = _faiss()
    path = Path(path)
    meta = {"format": INDEX_FORMAT, "fingerprint": fingerprint, "dim": int(index.d),
            "index_type": index_type, "n_tiles": int(index.ntotal), "tile_ids": list(tile_ids)}
    with atomic_group([path, sidecar_path(path)]) as (tmp_idx, tmp_meta):
        faiss.write_index(index, str(tmp_idx))
        tmp_meta.write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
    return path


def read_sidecar(path) -> dict:
    side = sidecar_path(path)
    if not side.exists():
        raise SlicecliError(f"index has no sidecar {side.name} (not written by slicecli?); "
                            "delete it or pass another --index", path=path)
    try:
        meta = json.loads(side.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SlicecliError(f"index sidecar is not valid JSON ({exc})", path=side) from None
    if not isinstance(meta, dict) or meta.get("format") != INDEX_FORMAT:
        raise SlicecliError(f"index sidecar is not a {INDEX_FORMAT!r} file", path=side)
    for k in ("fingerprint", "dim", "index_type", "tile_ids"):
        if k not in meta:
            raise SlicecliError(f"index sidecar lacks {k!r}", path=side)
    return meta


def open_index(path, *, fingerprint: str, dim: int | None, tile_ids, index_type: str, nprobe: int = 16,
               ef_search: int = 128):
    """Load the index at ``path`` if it exists and matches this run; None if there is none.

    A mismatch (encoder fingerprint, dimension, index type, tile list) is a one-line
    :class:`SlicecliError` naming the file; the file is left as it is.
    """
    path = Path(path)
    if not path.exists():
        return None
    if path.is_dir():
        raise SlicecliError("--index is a directory; give a file path", path=path)
    meta = read_sidecar(path)
    if meta["fingerprint"] != fingerprint or (dim is not None and int(meta["dim"]) != int(dim)):
        raise SlicecliError(f"index was built with encoder {meta['fingerprint']!r} (dim {meta['dim']}); "
                            f"this run uses {fingerprint!r} (dim {dim}): delete it or pass another --index",
                            path=path)
    if meta["index_type"] != index_type:
        raise SlicecliError(f"index is of type {meta['index_type']!r}, this run asks for {index_type!r}: "
                            "delete it or pass another --index", path=path)
    tile_ids = list(tile_ids)
    if meta["tile_ids"] != tile_ids:
        theirs, ours = set(meta["tile_ids"]), set(tile_ids)
        detail = (f"{len(ours - theirs)} tile(s) not in it, {len(theirs - ours)} extra"
                  if theirs != ours else "same tiles in another order")
        raise SlicecliError(f"index holds another tile list ({len(meta['tile_ids'])} tiles vs {len(tile_ids)}; "
                            f"{detail}): delete it or pass another --index", path=path)
    faiss = _faiss()
    try:
        index = faiss.read_index(str(path))
    except RuntimeError as exc:
        msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else "unreadable"
        raise SlicecliError(f"cannot read FAISS index ({msg})", path=path) from None
    if index.ntotal != len(tile_ids) or index.d != int(meta["dim"]):
        raise SlicecliError(f"index holds {index.ntotal} vectors of dim {index.d}, its sidecar says "
                            f"{len(tile_ids)} of dim {meta['dim']}", path=path)
    ivf = faiss.try_extract_index_ivf(index) if hasattr(faiss, "try_extract_index_ivf") else None
    if ivf is not None:
        ivf.nprobe = min(nprobe, ivf.nlist)
    if hasattr(index, "hnsw"):
        index.hnsw.efSearch = ef_search
    return index


def search_chunked(index, q_emb, k: int, *, chunk: int = 4096, progress=None):
    """Top-``k`` (scores, tile indices) per query, searched ``chunk`` queries at a time.

    Memory: the (N, k) results plus one chunk. Fewer than ``k`` results (k > M) are padded
    with score -inf, index -1.
    """
    q_emb = np.ascontiguousarray(q_emb, dtype=np.float32)
    n = len(q_emb)
    k = int(k)
    kk = min(k, index.ntotal)
    scores = np.full((n, k), -np.inf, np.float32)
    ids = np.full((n, k), -1, np.int64)
    for a in range(0, n, max(1, int(chunk))):
        b = min(n, a + chunk)
        if kk > 0:
            s, i = index.search(q_emb[a:b], kk)
            ok = i >= 0
            scores[a:b, :kk] = np.where(ok, s, -np.inf)
            ids[a:b, :kk] = i
        if progress is not None:
            progress(b - a)
    return scores, ids
