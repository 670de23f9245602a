"""The local executor: this process (``workers <= 1``) or a forked process pool."""

from __future__ import annotations

import os
import signal

_STATE = {}


def _pool_init(init, init_args):
    # a forked worker inherits the parent's Python SIGTERM handler (ray.init() installs one); a
    # Python handler only runs between bytecodes, so Pool.terminate()'s SIGTERM could be swallowed
    # while the worker waits in the task queue's lock, and pool.join() then waits forever
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if hasattr(signal, "pthread_sigmask"):  # blocked by _pool_map across the fork: deliver it now
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
    _STATE["state"] = init(*init_args)


def _pool_call(job):
    i, call, chunk = job
    return i, call(_STATE["state"], chunk)


def map_chunks(ex, init, init_args, call, chunks, stats):
    if ex.workers <= 1:
        state = init(*init_args)
        return ((i, call(state, chunks[i])) for i in range(len(chunks)))
    return _pool_map(ex, init, init_args, call, chunks)


def _pool_map(ex, init, init_args, call, chunks):
    import multiprocessing as mp

    # fork: the workers start with the parent's imports (numba kernels, torch) already loaded
    ctx = mp.get_context("fork") if hasattr(os, "fork") else mp.get_context()
    # SIGTERM blocked while the workers fork: one that arrived before _pool_init restored the
    # default would otherwise run the inherited handler and be gone
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM}) if hasattr(signal, "pthread_sigmask") else None
    try:
        pool = ctx.Pool(ex.workers, initializer=_pool_init, initargs=(init, init_args))
    finally:
        if mask is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
    done = False
    try:
        # a generator: the pool's feeder pulls chunks as the pipe to the workers drains, so lazily
        # built chunks are not all built up front
        yield from pool.imap_unordered(_pool_call, ((i, call, chunks[i]) for i in range(len(chunks))), chunksize=1)
        done = True
    finally:
        # every result read: the workers leave on the pool's own sentinels, no signal needed;
        # an error or a consumer that stopped early: stop them now
        if done:
            pool.close()
        else:
            pool.terminate()
        pool.join()
