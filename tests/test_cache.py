"""slicecli.cache: content keys (digest) and the frozen-array memo. A frozen array (read-only,
owning its bytes) is hashed once; anything else every time, so a changed image never keeps an
old key (that would hand one query's features or truth to another)."""

import numpy as np
import pytest

from slicecli import cache


def _counting(monkeypatch):
    """The hashes computed from now on (each a BLAKE2b of an image's bytes)."""
    import hashlib

    calls = []
    real = hashlib.blake2b

    def counted(data, **kw):
        calls.append(len(data))
        return real(data, **kw)

    monkeypatch.setattr(cache.hashlib, "blake2b", counted)
    return calls


def test_a_frozen_array_is_hashed_once_and_others_every_time(monkeypatch):
    calls = _counting(monkeypatch)
    a = cache.freeze(np.arange(12, dtype=np.uint8).reshape(3, 4))
    assert not a.flags.writeable and a.base is None
    k = cache.digest(a)
    assert cache.digest(a) == k and len(calls) == 1
    w = np.arange(12, dtype=np.uint8).reshape(3, 4)  # same content, writeable: its key is recomputed
    assert cache.digest(w) == k and cache.digest(w) == k and len(calls) == 3
    w[0, 0] = 7  # and follows a change
    assert cache.digest(w) != k
    v = a[:, :2]  # a read-only view: its base could be another array's, so it is hashed each time
    cache.digest(v), cache.digest(v)
    assert len(calls) == 6


def test_freeze_copies_a_view_and_the_memo_is_bounded(monkeypatch):
    base = np.zeros((4, 4), np.uint8)
    view = base[1:3]
    f = cache.freeze(view)
    assert f.base is None and np.array_equal(f, view) and base.flags.writeable  # the view's owner untouched
    with pytest.raises(ValueError):
        f[0, 0] = 1
    calls = _counting(monkeypatch)
    arrays = [cache.freeze(np.full(3, i, np.uint8)) for i in range(cache.FROZEN_DIGESTS + 1)]
    keys = [cache.digest(x) for x in arrays]
    assert len(calls) == len(arrays)
    assert cache.digest(arrays[0]) == keys[0] and len(calls) == len(arrays) + 1  # dropped: hashed again
