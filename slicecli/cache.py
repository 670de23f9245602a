"""What a worker keeps between the pairs it gets: a bounded least-recently-used cache
(:class:`LRU`) keyed by the content of the images (:func:`digest`), so a query's side of the work
(bev's slices, templates and their spectra; the depth truth's per-slice ground offsets) is done
once for all its candidate tiles and a tile's side (its features and spectrum) once for every
query that retrieved it.

Keys are content digests, not ids: DReSS-D shifts a query's tile by its own offset and the
orientation noise rolls each panorama by its own angle, so the same ``ref_id`` can be two
different images; the digest of the bytes the estimator actually sees cannot mix them up.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np


#: frozen arrays whose digest is kept (:func:`digest`): a worker's current query's panorama and
#: depth, the tiles it decoded last (its whole tile cache, 64)
FROZEN_DIGESTS = 72
_frozen = OrderedDict()  # id -> (the array itself, its key): held, so the id is not reused


def digest(arr: np.ndarray) -> tuple:
    """A key for an image's content: ``(shape, dtype, 128-bit BLAKE2b of its bytes)``; ~1 ms per MB.

    A *frozen* array (:func:`freeze`: read-only and owning its bytes, e.g. a worker's decoded
    panorama, depth or tile) cannot change, so its key is computed once while it is among the
    last :data:`FROZEN_DIGESTS` frozen arrays asked for: a pair no longer pays ~2 ms per image for
    the keys of images its query's other pairs already hashed. Any other array is hashed each time."""
    if isinstance(arr, np.ndarray) and not arr.flags.writeable and arr.base is None:
        hit = _frozen.get(id(arr))
        if hit is not None and hit[0] is arr:
            _frozen.move_to_end(id(arr))
            return hit[1]
        key = _content_key(arr)
        _frozen[id(arr)] = (arr, key)
        while len(_frozen) > FROZEN_DIGESTS:
            _frozen.popitem(last=False)
        return key
    return _content_key(arr)


def _content_key(arr) -> tuple:
    a = np.ascontiguousarray(arr)
    return a.shape, a.dtype.str, hashlib.blake2b(a.data, digest_size=16).digest()


def freeze(arr: np.ndarray) -> np.ndarray:
    """``arr`` read-only and owning its bytes (a copy if it is a view): an image that no one will
    change, whose :func:`digest` is then computed once."""
    a = np.ascontiguousarray(arr)
    if a.base is not None:
        a = a.copy()
    a.setflags(write=False)
    return a


class LRU:
    """A dict of at most ``size`` entries (``size >= 1``); :meth:`get` builds a missing entry
    with ``make()`` and drops the least recently used one beyond ``size``. ``hits`` and
    ``misses`` count the lookups (tests, benchmarks)."""

    def __init__(self, size: int):
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ValueError(f"cache size must be an integer >= 1, got {size!r}")
        self.size = size
        self._d = OrderedDict()
        self.hits = self.misses = 0

    def __len__(self):
        return len(self._d)

    def get(self, key, make):
        if key in self._d:
            self.hits += 1
            self._d.move_to_end(key)
            return self._d[key]
        self.misses += 1
        value = make()
        self._d[key] = value
        while len(self._d) > self.size:
            self._d.popitem(last=False)
        return value
