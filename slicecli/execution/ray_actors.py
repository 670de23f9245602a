"""The Ray executor: one actor per worker holds the expensive state (an estimator with its
network loaded once, an encoder); the driver hands out chunks, at most two in flight per actor
so none waits between chunks, and is the only one that sees results.

A chunk whose actor died (the process was killed, the node went away) goes back to the queue,
up to ``retries`` times, and the dead actor is replaced; the queue is served only by actors
known to be alive (a replacement first answers a ping), so when the node that is gone held
the cluster's room for the replacement, the surviving actors take its chunks. Results are only
yielded once they are back on the driver, so a retried chunk is neither lost nor duplicated.
Each result comes back with the Ray node id of the actor that made it: ``stats`` counts nodes
by node id (two nodes on one host are two nodes). An error raised by the stage's
own code (a bad pair without ``--skip-bad``, a checkpoint that does not fit) comes back as
that error, not as a Ray wrapper.

Fault injection for tests: with ``SLICECLI_FAULT_ACTOR_DIE=PATH`` in the driver's environment,
the first actor to start a chunk while PATH does not exist creates PATH and exits at once (its
chunk is then retried).
"""

from __future__ import annotations

import contextlib
import os
from collections import Counter, deque

from slicecli.errors import SlicecliError

FAULT_ENV = "SLICECLI_FAULT_ACTOR_DIE"
#: Object store of a Ray started for one run: the chunks and results are small.
LOCAL_OBJECT_STORE_BYTES = 128 << 20
IN_FLIGHT_PER_ACTOR = 2
LOOPBACK = "127.0.0.1"
#: Ray's switch between a cluster node (its servers on every interface) and a single machine's
#: node on loopback (named for the platforms where that is its default).
SINGLE_NODE_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
#: How long the driver waits, with no chunk in flight, for a replacement actor to start before
#: it gives up (no node has room for it: the cluster lost the nodes that had).
ACTOR_START_TIMEOUT_S = 300.0


def _import_ray():
    try:
        import ray
    except ImportError as exc:
        raise SlicecliError(f"the ray executor needs Ray ({exc}): pip install 'slicecli[ray]'") from None
    return ray


class _Worker:
    """Actor body (decorated with ``ray.remote`` on first use: Ray stays optional)."""

    def __init__(self, init, init_args, die_once=None):
        import ray

        self.die_once = die_once
        self.error = None
        self.node_id = ray.get_runtime_context().get_node_id()
        try:
            self.state = init(*init_args)
        except SlicecliError as exc:  # reported by the first chunk, as the local executor would
            self.state, self.error = None, exc

    def node(self):
        """The Ray node id (hex) this actor runs on; answering it says the actor is alive."""
        return self.node_id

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
        return self.node_id, call(self.state, chunk)


@contextlib.contextmanager
def _loopback_only(ray):
    """While a Ray for this run alone starts: its node on 127.0.0.1, so its GCS, raylet, workers
    and agents bind loopback only. On Linux Ray swaps a loopback node address for the machine's
    reachable one and its servers then bind every interface, unless it is told that the node
    is no cluster member: ``ENABLE_RAY_CLUSTER``, read by ``ray.init`` in this process, and the
    environment variable it comes from, for the processes Ray starts."""
    constants = getattr(getattr(ray, "_private", None), "ray_constants", None)
    flag_before = getattr(constants, "ENABLE_RAY_CLUSTER", None)  # None: a Ray without the switch
    env_before = os.environ.get(SINGLE_NODE_ENV)
    os.environ[SINGLE_NODE_ENV] = "0"
    if flag_before is not None:
        constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        if flag_before is not None:
            constants.ENABLE_RAY_CLUSTER = flag_before
        if env_before is None:
            os.environ.pop(SINGLE_NODE_ENV, None)
        else:
            os.environ[SINGLE_NODE_ENV] = env_before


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
            with _loopback_only(ray):
                # "local": a new Ray even where RAY_ADDRESS or a `ray start` of this machine is found
                ray.init(address="local", num_cpus=ex.workers, object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                         _node_ip_address=LOOPBACK, **kw)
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
    # per slot: the actor, its generation (bumped on each replacement), whether it may be given
    # chunks (the first actors at once, as the resource check found room; a replacement once it
    # answered a ping), how many replacements in a row died before answering
    slots, gen, live, failed_starts = [], [], [], []
    pending = {}  # chunk ObjectRef -> (slot, generation, chunk index)
    pings = {}  # ping ObjectRef -> (slot, generation)
    attempts = [0] * len(chunks)
    queue = deque(range(len(chunks)))
    per_node = Counter()  # Ray node id -> chunks whose results came back from it
    retried = 0

    def submit():
        for slot in range(len(slots)):
            while live[slot] and queue and sum(1 for s, _, _ in pending.values() if s == slot) < IN_FLIGHT_PER_ACTOR:
                i = queue.popleft()
                pending[slots[slot].run.remote(call, chunks[i])] = (slot, gen[slot], i)

    def replace(slot):
        ray.kill(slots[slot], no_restart=True)
        slots[slot] = actor_cls.remote(init, init_args, die_once)
        gen[slot] += 1
        live[slot] = False
        pings[slots[slot].node.remote()] = (slot, gen[slot])

    try:
        _check_resources(ray, ex)
        for _ in range(min(ex.workers, len(chunks))):
            slots.append(actor_cls.remote(init, init_args, die_once))
            gen.append(0)
            live.append(True)
            failed_starts.append(0)
        submit()
        while queue or pending:
            if not pending and not pings:
                raise SlicecliError(f"ray: every worker died and none could be restarted ({ex.retries} tries each); "
                                    f"{len(queue)} chunks not done")
            # with no chunk in flight only replacements are awaited: they may never find room
            ready, _ = ray.wait(list(pending) + list(pings), num_returns=1,
                                timeout=None if pending else ACTOR_START_TIMEOUT_S)
            if not ready:
                raise SlicecliError(f"ray: no worker could start for {ACTOR_START_TIMEOUT_S:g} s (no node of the cluster "
                                    f"has 1 free CPU and {ex.gpus_per_worker:g} GPUs); {len(queue)} chunks not done")
            ref = ready[0]
            if ref in pings:
                slot, g = pings.pop(ref)
                if g != gen[slot]:
                    continue
                try:
                    ray.get(ref)
                except RayActorError:
                    failed_starts[slot] += 1
                    if failed_starts[slot] <= ex.retries:
                        replace(slot)
                    continue
                live[slot], failed_starts[slot] = True, 0
                submit()
                continue
            slot, g, i = pending.pop(ref)
            try:
                node, result = ray.get(ref)
            except RayActorError as exc:
                attempts[i] += 1
                retried += 1
                if attempts[i] > ex.retries:
                    raise SlicecliError(f"ray: chunk {i} failed {attempts[i]} times, its worker died each time "
                                        f"(last: {str(exc).splitlines()[0]})") from None
                queue.appendleft(i)
                if g == gen[slot]:  # first news of this death: replace the actor once
                    replace(slot)
                submit()
                continue
            except RayTaskError as exc:
                cause = getattr(exc, "cause", None)
                if isinstance(cause, Exception):
                    raise cause from None
                raise
            per_node[node] += 1
            yield i, result
            submit()
        # a stage that maps several times (retrieval: tiles, then queries) reports them together
        per_node.update(stats.get("chunks_per_node") or {})
        stats.update(address=address, nodes=len(per_node), chunks_per_node=dict(sorted(per_node.items())),
                     retried_chunks=stats.get("retried_chunks", 0) + retried,
                     gpus_per_worker=float(ex.gpus_per_worker))
    finally:
        for a in slots:
            try:
                ray.kill(a, no_restart=True)
            except Exception:  # noqa: BLE001 - already gone
                pass
        if started:
            ray.shutdown()
