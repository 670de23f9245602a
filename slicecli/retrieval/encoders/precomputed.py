"""The ``precomputed`` encoder: embeddings computed elsewhere, read from files."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.retrieval.encoders.base import Encoder, l2_normalise, query_id_of, tile_id_of


class PrecomputedEncoder(Encoder):
    """Embeddings computed elsewhere: a directory with ``queries.npy`` (N, D), ``query_ids.txt``
    (N lines), ``tiles.npy`` (M, D), ``tile_ids.txt`` (M lines).

    Query ids are panoids (or panorama file names, which are reduced to their panoid); tile ids
    are tile file names (``.png`` optional). Rows are L2-normalised on load.
    """

    name = "precomputed"
    FILES = ("queries.npy", "query_ids.txt", "tiles.npy", "tile_ids.txt")

    def __init__(self, weights):
        if weights is None:
            raise SlicecliError("encoder 'precomputed' needs --weights DIR with " + ", ".join(self.FILES))
        self.dir = Path(weights)
        if not self.dir.is_dir():
            raise SlicecliError("--weights for encoder 'precomputed' must be a directory holding "
                                + ", ".join(self.FILES), path=self.dir)
        missing = [f for f in self.FILES if not (self.dir / f).exists()]
        if missing:
            raise SlicecliError(f"missing {', '.join(missing)} (need {', '.join(self.FILES)})", path=self.dir)
        self._q = self._load("queries.npy", "query_ids.txt", query=True)
        self._t = self._load("tiles.npy", "tile_ids.txt", query=False)
        if self._q[0].shape[1] != self._t[0].shape[1]:
            raise SlicecliError(f"queries.npy has dim {self._q[0].shape[1]}, tiles.npy has dim "
                                f"{self._t[0].shape[1]}: query and tile embeddings must share one space",
                                path=self.dir)
        self.dim = int(self._t[0].shape[1])
        h = hashlib.sha256()
        for f in ("tiles.npy", "tile_ids.txt"):
            h.update((self.dir / f).read_bytes())
        self._digest = h.hexdigest()[:16]

    def _load(self, npy, ids_txt, *, query):
        p = self.dir / npy
        from slicecli.formats import load_npy

        arr = load_npy(p)
        if arr.ndim != 2 or arr.shape[1] < 1:
            raise SlicecliError(f"expected a 2-D (count, dim) array, got shape {arr.shape}", path=p)
        if not np.issubdtype(arr.dtype, np.number):
            raise SlicecliError(f"expected numbers, got dtype {arr.dtype}", path=p)
        ip = self.dir / ids_txt
        try:
            ids = [t.strip() for t in ip.read_text(encoding="utf-8-sig").splitlines() if t.strip()]
        except UnicodeDecodeError:
            raise SlicecliError("not UTF-8 text", path=ip) from None
        if len(ids) != len(arr):
            raise SlicecliError(f"{len(ids)} ids but {npy} has {len(arr)} rows", path=ip)
        key = query_id_of if query else (lambda s: s if s.endswith(".png") else s + ".png")
        ids = [key(i) for i in ids]
        seen = {}
        for n, i in enumerate(ids, start=1):
            if i in seen:
                raise SlicecliError(f"duplicate id {i!r} (lines {seen[i]} and {n})", path=ip)
            seen[i] = n
        emb = l2_normalise(arr, what=f"rows of {npy}", path=p)
        return emb, {i: n for n, i in enumerate(ids)}, ip

    def fingerprint(self) -> str:
        return f"precomputed:dim={self.dim}:tiles-sha256={self._digest}"

    def _pick(self, table, ids, what):
        emb, pos, ip = table
        missing = [i for i in ids if i not in pos]
        if missing:
            raise SlicecliError(f"{len(missing)} of {len(ids)} {what} have no embedding "
                                f"(first: {', '.join(missing[:3])})", path=ip)
        return emb[[pos[i] for i in ids]]

    def encode_queries(self, paths, ids=None):
        ids = [query_id_of(p) for p in paths] if ids is None else list(ids)
        return self._pick(self._q, ids, "queries")

    def encode_tiles(self, paths, ids=None):
        ids = [tile_id_of(p) for p in paths] if ids is None else list(ids)
        return self._pick(self._t, [i if i.endswith(".png") else i + ".png" for i in ids], "tiles")
