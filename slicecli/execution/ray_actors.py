"""The Ray executor: one actor per worker holds the expensive state (an estimator with its
network loaded once, an encoder); the driver hands out chunks, at most two in flight per actor
so none waits between chunks, and is the only one that sees results.

A chunk whose actor died (the process was killed, the node went away) is handed again to a
fresh actor, up to ``retries`` times; results are only yielded once they are back on the
driver, so a retried chunk is neither lost nor duplicated. An error raised by the stage's
own code (a bad pair without ``--skip-bad``, a checkpoint that does not fit) comes back as
that error, not as a Ray wrapper.

Fault injection for tests: with ``SLICECLI_FAULT_ACTOR_DIE=PATH`` in the driver's environment,
the first actor to start a chunk while PATH does not exist creates PATH and exits at once (its
chunk is then retried).
"""

from __future__ import annotations

import contextlib
import os
import socket
from collections import deque

from slicecli.errors import SlicecliError

FAULT_ENV = "SLICECLI_FAULT_ACTOR_DIE"
#: Object store of a Ray started for one run: the chunks and results are small.
LOCAL_OBJECT_STORE_BYTES = 128 << 20
IN_FLIGHT_PER_ACTOR = 2


def _import_ray():
    try:
        import ray
    except ImportError as exc:
        raise SlicecliError(f"the ray executor needs Ray ({exc}): pip install 'slicecli[ray]'") from None
    return ray


class _Worker:
    """Actor body (decorated with ``ray.remote`` on first use: Ray stays optional)."""

    def __init__(self, init, init_args, die_once=None):
        self.die_once = die_once
        self.error = None
        try:
            self.state = init(*init_args)
        except SlicecliError as exc:  # reported by the first chunk, as the local executor would
            self.state, self.error = None, exc

    def where(self):
        return socket.gethostname(), os.getpid()

    def run(self, call, chunk):
        if self.die_once:
            try:
                fd = os.open(self.die_once, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                pass
            else:
                os.close(fd)
                os._exit(17)
        if self.error is not None:
            raise self.error
        return call(self.state, chunk)


def _connect(ray, ex):
    """(started by us?, address text)."""
    if ray.is_initialized():
        ctx = ray.get_runtime_context()
        return False, getattr(ctx, "gcs_address", None) or "running"
    kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        if ex.address:
            ray.init(address=ex.address, **kw)
        else:
            ray.init(num_cpus=ex.workers, object_store_memory=LOCAL_OBJECT_STORE_BYTES, **kw)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray cluster at {ex.address}" if ex.address else "a local Ray"
        raise SlicecliError(f"could not start or join {where}: {str(exc).splitlines()[0] if str(exc) else exc}") from None
    return True, ex.address or "local"


@contextlib.contextmanager
def session(ex):
    """Connect to (or start) Ray for several stages; the stages' :func:`map_chunks` calls find
    it running and leave it up; it is shut down at the end if it was started here."""
    ray = _import_ray()
    started, _ = _connect(ray, ex)
    try:
        yield
    finally:
        if started:
            ray.shutdown()


def _check_resources(ray, ex):
    res = ray.cluster_resources()
    cpus, gpus = float(res.get("CPU", 0)), float(res.get("GPU", 0))
    need_g = ex.workers * float(ex.gpus_per_worker)
    if cpus < ex.workers or gpus + 1e-9 < need_g:
        raise SlicecliError(f"the Ray cluster has {cpus:g} CPUs and {gpus:g} GPUs; {ex.workers} workers with 1 CPU and "
                            f"{ex.gpus_per_worker:g} GPUs each need {ex.workers} and {need_g:g}")


def map_chunks(ex, init, init_args, call, chunks, stats):
    ray = _import_ray()
    from ray.exceptions import RayActorError, RayTaskError

    started, address = _connect(ray, ex)
    actor_cls = ray.remote(num_cpus=1, num_gpus=float(ex.gpus_per_worker), max_restarts=0)(_Worker)
    die_once = os.environ.get(FAULT_ENV) or None
    slots, gen = [], []
    pending = {}  # ObjectRef -> (slot, generation, chunk index)
    attempts = [0] * len(chunks)
    queue = deque(range(len(chunks)))
    retried = 0

    def new_actor():
        return actor_cls.remote(init, init_args, die_once)

    def submit(slot):
        while queue and sum(1 for s, _, _ in pending.values() if s == slot) < IN_FLIGHT_PER_ACTOR:
            i = queue.popleft()
            pending[slots[slot].run.remote(call, chunks[i])] = (slot, gen[slot], i)

    try:
        _check_resources(ray, ex)
        for _ in range(min(ex.workers, len(chunks))):
            slots.append(new_actor())
            gen.append(0)
        for s in range(len(slots)):
            submit(s)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            slot, g, i = pending.pop(ref)
            try:
                result = ray.get(ref)
            except RayActorError as exc:
                attempts[i] += 1
                retried += 1
                if attempts[i] > ex.retries:
                    raise SlicecliError(f"ray: chunk {i} failed {attempts[i]} times, its worker died each time "
                                        f"(last: {str(exc).splitlines()[0]})") from None
                queue.appendleft(i)
                if g == gen[slot]:  # first news of this death: replace the actor once
                    ray.kill(slots[slot], no_restart=True)
                    slots[slot] = new_actor()
                    gen[slot] += 1
                submit(slot)
                continue
            except RayTaskError as exc:
                cause = getattr(exc, "cause", None)
                if isinstance(cause, Exception):
                    raise cause from None
                raise
            yield i, result
            submit(slot)
        try:
            stats["nodes"] = len({h for h, _ in ray.get([a.where.remote() for a in slots])})
        except RayActorError:
            stats["nodes"] = None
        stats.update(address=address, retried_chunks=retried, gpus_per_worker=float(ex.gpus_per_worker))
    finally:
        for a in slots:
            try:
                ray.kill(a, no_restart=True)
            except Exception:  # noqa: BLE001 - already gone
                pass
        if started:
            ray.shutdown()
