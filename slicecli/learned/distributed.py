"""Data-parallel training across processes (``torchrun --nproc_per_node N [--nnodes M ...] -m
slicecli train ...``): the process group, rank / world helpers, step sharding and the
collectives the one training loop (:mod:`slicecli.learned.trainer`) and the families use.

Without torchrun's environment (``RANK``, ``WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``)
nothing here starts a process group, :func:`world_size` is 1 and every collective returns its
input unchanged (the same tensor object): one-process runs are bitwise what they were.

Semantics (those of ``DistributedDataParallel`` with a ``DistributedSampler``, made exact for
uneven shards):

* every rank builds the same epoch plan (seeded, :func:`slicecli.learned.trainer.panorama_epoch`)
  and takes its share of each global step, ``step[rank::world]`` (:func:`shard`): the global
  order is the one-process order, the global batch is kept, the per-rank batch is
  ``batch / world`` (refused when it does not divide, :func:`check_batch`);
* each rank's loss is its **share** of the global batch's loss: its local sum over the global
  normaliser (:func:`global_sum` of the per-rank counts), so the *sum* of the ranks' gradients
  (:func:`sum_gradients`) is the gradient of the global batch, also when a short last step
  leaves a rank fewer samples or none (plain DDP averages per-rank means, equal to this only
  when every rank has the same count);
* the gradients are summed in one flat all-reduce after the backward (NCCL on CUDA, gloo on the
  CPU); every rank then takes the same optimiser step, so the weights stay identical and a
  checkpoint (written by rank 0 only) does not depend on the number of ranks.

A collective that fails (a rank was killed, a node lost) raises :class:`RankLost`, a one-line
user error; the trainer adds which checkpoint is intact.
"""

from __future__ import annotations

import os
import signal
import threading
from contextlib import contextmanager
from datetime import timedelta

from slicecli.errors import SlicecliError, first_line

LAUNCH_ENV = ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")
TIMEOUT_S = 1800  # a collective waits this long (rank 0 validates while the others wait)


class RankLost(SlicecliError):
    """A collective failed: another rank (or the launcher) ended the run. The process leaves
    right after its error line (``hard_exit``, :func:`slicecli.cli.main`), without tearing down
    the process group: a gloo group whose peer is gone can abort the process as it is destroyed,
    in :func:`session` or in the interpreter's own teardown (std::terminate, exit -6 instead of
    the error's 2)."""

    hard_exit = True


def launched() -> bool:
    """True when torchrun's (or an equivalent launcher's) environment asks for a process group."""
    return all(k in os.environ for k in LAUNCH_ENV)


def env_rank() -> int:
    """The rank the launcher's environment gives this process (0 when not launched): known before
    the group starts."""
    return int(os.environ["RANK"]) if launched() else 0


def _dist():
    import torch.distributed as dist

    return dist if dist.is_available() and dist.is_initialized() else None


def world_size() -> int:
    """Processes in the group (1 without one)."""
    d = _dist()
    return d.get_world_size() if d else 1


def rank() -> int:
    """This process's rank (0 without a group)."""
    d = _dist()
    return d.get_rank() if d else 0


def is_main() -> bool:
    """Rank 0: the one that validates, writes checkpoints, prints and shows the progress bar."""
    return rank() == 0


def rank_device(device: str) -> str:
    """The device of this rank: a bare ``cuda`` is ``cuda:LOCAL_RANK`` in a launched group."""
    if str(device) == "cuda" and launched():
        return f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
    return str(device)


def _on_sigterm(signum, frame):
    raise RankLost(f"rank {rank()} of {world_size()}: stopped by the launcher (SIGTERM: another rank failed)")


@contextmanager
def session(device: str = "cpu"):
    """Start the process group when launched (``env://``; NCCL for a CUDA device, gloo on the CPU)
    and end it afterwards; yields this rank's device. A group that already exists (started by the
    caller) is used and left running; without a launcher nothing is started."""
    import torch

    device = rank_device(device)
    if _dist() is not None or not launched():
        yield device
        return
    import torch.distributed as dist

    cuda = device.startswith("cuda")
    if cuda:
        torch.cuda.set_device(torch.device(device))
    try:
        dist.init_process_group("nccl" if cuda else "gloo", init_method="env://", timeout=timedelta(seconds=TIMEOUT_S))
    except (RuntimeError, ValueError) as exc:
        raise SlicecliError(f"cannot join the process group at {os.environ['MASTER_ADDR']}:{os.environ['MASTER_PORT']} "
                            f"(rank {os.environ['RANK']} of {os.environ['WORLD_SIZE']}): {_first_line(exc)}") from None
    main_thread = threading.current_thread() is threading.main_thread()  # signal handlers live there only
    old = signal.signal(signal.SIGTERM, _on_sigterm) if main_thread else None
    lost = False
    try:
        yield device
        # every rank reaches the teardown before any closes its connections: a gloo pair whose
        # peer has already gone can abort the process as it is destroyed (std::terminate, exit -6)
        barrier()
    except RankLost:
        lost = True  # the peer is gone: destroying the group is what aborts; the process exits now
        raise
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, old)
        if not lost:
            dist.destroy_process_group()


def _first_line(exc) -> str:
    return first_line(exc)[:300]


@contextmanager
def _collective(what: str):
    try:
        yield
    except RuntimeError as exc:
        raise RankLost(f"rank {rank()} of {world_size()}: {what} failed, another rank is gone "
                       f"({_first_line(exc)})") from None


def check_batch(batch: int | None, what: str, w: int | None = None) -> int:
    """The per-rank batch ``batch / world`` (``w``: the world size, default the group's); refuses a
    batch the world size does not divide (and a family without a shardable batch, ``batch`` None,
    in a group)."""
    w = world_size() if w is None else w
    if w == 1:
        return batch
    if batch is None:
        raise SlicecliError(f"{what} does not support distributed training (no global batch to shard)")
    if batch % w:
        raise SlicecliError(f"the global batch {batch} of {what} does not divide among {w} ranks "
                            f"(per-rank batch = batch / world size): choose a multiple of {w}")
    return batch // w


def shard(items, r: int | None = None, w: int | None = None):
    """This rank's share of one global step's items: ``items[rank::world]`` (DistributedSampler's
    interleaving; the ranks' shares together are the step, in its order)."""
    r = rank() if r is None else r
    w = world_size() if w is None else w
    return items if w == 1 else items[r::w]


def global_sum(t):
    """``t`` summed over the ranks (a new tensor); ``t`` itself without a group. For the
    normalisers of the loss shares: counts and weight sums."""
    d = _dist()
    if d is None or d.get_world_size() == 1:
        return t
    out = t.detach().clone()
    with _collective("summing the loss normalisers"):
        d.all_reduce(out)
    return out


def sum_gradients(model):
    """Sum every parameter's gradient over the ranks, in one flat all-reduce (a rank without
    samples contributes zeros). A parameter without a gradient on every rank keeps none, so the
    optimiser skips it as in one process. No-op without a group."""
    import torch

    d = _dist()
    if d is None or d.get_world_size() == 1:
        return
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        return
    ref = params[0]
    flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1).to(ref.dtype)
                      for p in params]
                     + [torch.tensor([float(p.grad is not None) for p in params], dtype=ref.dtype, device=ref.device)])
    with _collective("summing the gradients"):
        d.all_reduce(flat)
    has = flat[-len(params):]
    o = 0
    for p, h in zip(params, has.tolist(), strict=True):
        n = p.numel()
        # a view of the one summed buffer (copied only to another dtype): the concatenation is the one copy
        p.grad = flat[o:o + n].view_as(p).to(p.dtype) if h > 0 else None
        o += n


def broadcast_parameters(model):
    """Rank 0's parameters and buffers on every rank (all ranks start from the same weights)."""
    d = _dist()
    if d is None or d.get_world_size() == 1:
        return
    import torch

    with torch.no_grad(), _collective("broadcasting the weights"):
        for t in list(model.parameters()) + list(model.buffers()):
            d.broadcast(t.data, 0)


def gather_rows(x, counts: list):
    """The global step's rows from every rank's :func:`shard`, in the step's order, detached but
    for this rank's own ``x`` (with its gradient): ``x`` (counts[rank], ...) -> (sum(counts), ...),
    row ``k + world * j`` being rank k's row j. ``counts`` (every rank's row count) is known on
    every rank, so ranks pad to the largest and no sizes are exchanged."""
    import torch

    d = _dist()
    if d is None or d.get_world_size() == 1:
        return x
    r, m = d.get_rank(), max(counts)
    pad = torch.zeros((m, *x.shape[1:]), dtype=x.dtype, device=x.device)
    pad[:len(x)] = x.detach()
    parts = [torch.empty_like(pad) for _ in counts]
    with _collective("gathering the embeddings"):
        d.all_gather(parts, pad)
    blocks = torch.cat([x if k == r else parts[k][:c] for k, c in enumerate(counts)])
    w = len(counts)
    where = [k + w * j for k, c in enumerate(counts) for j in range(c)]  # step position of each block row
    inv = sorted(range(len(where)), key=where.__getitem__)
    return blocks[torch.tensor(inv, device=x.device)]


#: float64 slots of one rank's loss terms in :func:`sum_terms`: has-terms flag, key count, the
#: values, then the keys' UTF-8 bytes ("\x1f"-joined, one byte a slot).
TERMS_SLOTS = 256


def _pack_terms(terms: dict | None, device):
    """One rank's ``terms`` (str -> float) as a (TERMS_SLOTS,) float64 tensor (zeros for None;
    flag -1 when they do not fit)."""
    import torch

    row = torch.zeros(TERMS_SLOTS, dtype=torch.float64)
    if terms is None:
        return row.to(device)
    bad = [k for k in terms if "\x1f" in k or k.endswith("\x00")]
    if bad:  # the separator, or a trailing NUL the unpacking strips: a family's term name, not user input
        raise SlicecliError(f"loss term name {bad[0]!r} cannot be summed over the ranks (no \\x1f, no trailing NUL)")
    names = "\x1f".join(terms).encode("utf-8")
    if 2 + len(terms) + len(names) > TERMS_SLOTS:
        row[0] = -1
        return row.to(device)
    row[0], row[1] = 1, len(terms)
    row[2:2 + len(terms)] = torch.tensor([float(v) for v in terms.values()], dtype=torch.float64)
    row[2 + len(terms):2 + len(terms) + len(names)] = torch.tensor(list(names), dtype=torch.float64)
    return row.to(device)


def _unpack_terms(row: list) -> dict | None:
    if row[0] == 0:
        return None
    n = int(row[1])
    if n == 0:
        return {}
    names = bytes(int(b) for b in row[2 + n:]).rstrip(b"\x00").decode("utf-8")
    return dict(zip(names.split("\x1f"), row[2:2 + n], strict=True))


def sum_terms(terms: dict | None) -> dict | None:
    """The global step's loss terms: every rank's share (``None``: a rank without samples) summed
    per key in rank order; None when no rank had samples. ``terms`` itself without a group.
    ``terms``: str -> float (float64 on the way: Python floats pass exactly). One all-gather of a
    float64 row per rank (:data:`TERMS_SLOTS`, the keys packed in it, since a rank without samples
    does not know them), not a pickled object per step; the sum in rank order on every rank (an
    all-reduce may add in another order and round differently with more than two ranks)."""
    d = _dist()
    if d is None or d.get_world_size() == 1:
        return terms
    import torch

    device = torch.device("cuda", torch.cuda.current_device()) if d.get_backend() == "nccl" else "cpu"
    mine = _pack_terms(terms, device)
    rows = torch.empty(d.get_world_size() * TERMS_SLOTS, dtype=torch.float64, device=device)
    with _collective("collecting the loss terms"):
        d.all_gather_into_tensor(rows, mine)
    rows = rows.view(-1, TERMS_SLOTS).cpu().tolist()
    if any(r[0] < 0 for r in rows):
        raise SlicecliError(f"the loss terms of a step do not fit in {TERMS_SLOTS} slots (keys and values)")
    parts = [p for p in map(_unpack_terms, rows) if p is not None]
    if not parts:
        return None
    return {k: sum(p[k] for p in parts) for k in parts[0]}


def barrier():
    d = _dist()
    if d is not None and d.get_world_size() > 1:
        with _collective("waiting for the other ranks"):
            d.barrier()
