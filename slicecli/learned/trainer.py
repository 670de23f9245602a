"""The one training loop of the learned models (``slicecli train slice``, both slice families,
and ``slicecli train retrieval``).

:func:`train` runs a :class:`TrainingFamily` (what a model family brings: its data, network,
optimiser, learning-rate schedule, per-epoch steps, one optimisation step, validation, the
checkpoint's config and the epoch's report) through the shared skeleton:

1. seeded and deterministic (:func:`set_deterministic`: ``torch.manual_seed(seed)`` before the
   network is built; bitwise reproducible on the CPU);
2. the training / validation records (:meth:`TrainingFamily.load_records`; by default
   :func:`slicecli.learned.records.training_records`);
3. the family's network and optimiser; on ``resume`` the checkpoint's weights (strict check),
   optimiser state (a stripped checkpoint: a fresh optimiser) and history;
4. per epoch ``e``: the family's learning rate (once per epoch, or before every step with
   :attr:`TrainingFamily.lr_per_step`), its steps for ``e`` (:meth:`TrainingFamily.epoch_steps`:
   for the slice families :func:`panorama_epoch`, one RNG ``(seed, e)`` for the panorama order
   and orientation noise and one ``(seed, e, i)`` per panorama ``i``, so a resumed run equals an
   uninterrupted one), the progress bar, the epoch's training metrics from the step terms
   (:meth:`TrainingFamily.train_metrics`; by default their means), the validation hook, and
   :func:`end_epoch` (history, atomic checkpoint with :meth:`TrainingFamily.checkpoint_config`,
   one line per epoch).

Each step's inputs are built by :meth:`TrainingFamily.prepare` (in ``workers`` DataLoader
processes when asked) and the step runs its forward and update through the :class:`Stepper`
(``--amp`` autocast, the gradient sum over ranks). Under torchrun every rank runs this loop on
its share of each step (:mod:`slicecli.learned.distributed`); rank 0 alone validates, writes
checkpoints and prints.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.learned.distributed import (RankLost, broadcast_parameters, check_batch, is_main, session, shard,
                                          sum_gradients, sum_terms, world_size)
from slicecli.learned.records import training_records
from slicecli.learned.runtime import autocast


def set_deterministic(seed: int, threads: int | None = None, device: str = "cpu"):
    """Seeded and bitwise reproducible on the CPU. On CUDA only seeded: some kernels used here
    (bilinear upsampling's backward) have no deterministic CUDA version, so warn instead."""
    import torch

    if threads:
        torch.set_num_threads(int(threads))
    torch.manual_seed(int(seed))
    torch.use_deterministic_algorithms(True, warn_only=not str(device).startswith("cpu"))


def n_parameters(model) -> int:
    return sum(p.numel() for p in model.parameters())


def training_progress(progress, console):
    """``(bar or None, console)``: the trainers' progress bar on stderr (None when off)."""
    from rich.console import Console

    con = console or Console(stderr=True, highlight=False, soft_wrap=True)
    if not progress:
        return None, con
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn("training"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=con, transient=False), con


def end_epoch(out, model, optimizer, config_d, metrics, history, line, printer, extra=None):
    """What every trainer does after an epoch: append ``metrics`` to ``history``, write the
    checkpoint atomically (with ``extra``'s entries, e.g. the grad scaler's state), print
    ``line`` (+ time and path) on ``printer`` (the bar's console, so it appears above the bar).
    Returns the metrics with the history, as stored."""
    from slicecli.learned.checkpoint import save_checkpoint

    history.append(metrics)
    metrics = {**metrics, "history": history}
    save_checkpoint(out, model, config=config_d, epoch=metrics["epoch"], optimizer=optimizer, metrics=metrics,
                    extra=extra)
    printer.print(f"{line} ({metrics['seconds']:.0f} s) -> {out}")
    return metrics


def check_panorama_schedule(conf):
    """The checks every slice family's train conf starts with: ``supervision`` scene | camera,
    ``epochs`` and ``batch_panos`` >= 1 (one-line errors)."""
    if conf.supervision not in ("scene", "camera"):
        raise SlicecliError(f"train: supervision must be scene or camera, got {conf.supervision!r}")
    if conf.epochs < 1 or conf.batch_panos < 1:
        raise SlicecliError("train: epochs and batch_panos must be >= 1")


def split_sets(sets: dict | None, model_cls, train_cls):
    """A slice family's ``--set`` pairs -> (model conf overrides, train conf overrides): the keys
    of ``model_cls`` (but ``name``) and of ``train_cls``; any other key is an error."""
    from slicecli.config import check_keys

    mk = {f.name for f in fields(model_cls)} - {"name"}
    tk = {f.name for f in fields(train_cls)}
    sets = check_keys(train_cls, dict(sets or {}), "train", extra=mk)
    return {k: v for k, v in sets.items() if k in mk}, {k: v for k, v in sets.items() if k in tk}


def resume_state(out, resume: bool, model_from_dict, train_cls, t_over: dict):
    """``(checkpoint, model conf, train conf, first epoch)`` for ``--resume`` of an existing
    ``out`` (both confs as stored; of the overrides only ``epochs`` applies, to train on);
    ``(None, None, None, 0)`` for a fresh run."""
    from slicecli.learned.checkpoint import read_checkpoint

    out = Path(out)
    if not (resume and out.exists()):
        return None, None, None, 0
    ckpt = read_checkpoint(out)
    c = ckpt.get("config") or {}
    if not (isinstance(c.get("model"), dict) and isinstance(c.get("train"), dict)):
        raise SlicecliError("--resume needs a checkpoint written by `slicecli train slice`", path=out)
    tconf = train_cls(**{**c["train"], **{k: v for k, v in t_over.items() if k == "epochs"}})
    return ckpt, model_from_dict(c["model"]), tconf, int(ckpt.get("epoch", -1)) + 1


def panorama_epoch(seed: int, epoch: int, n: int, batch: int, rotation_noise: float):
    """Epoch ``epoch``'s steps over ``n`` training panoramas: a list of ``[(i, rotation deg,
    rng)]`` per step of ``batch`` panoramas, in the order of RNG ``(seed, epoch)``'s permutation,
    with its ``U(+-rotation_noise)`` orientation noise per panorama (none when 0) and one RNG
    ``(seed, epoch, i)`` per panorama for the family's own draws (tile shifts)."""
    rng = np.random.default_rng([int(seed), epoch])
    order = rng.permutation(n)
    rots = rng.uniform(-rotation_noise, rotation_noise, n) if rotation_noise > 0 else np.zeros(n)
    return [[(int(i), float(rots[i]), np.random.default_rng([int(seed), epoch, int(i)]))
             for i in order[s * batch:(s + 1) * batch]] for s in range(math.ceil(n / batch))]


def slice_metrics(errs, oris) -> dict:
    """Validation metrics of the slice families from per-pair errors: ``errs`` (m) and ``oris``
    (deg) lists of arrays -> slices, median / mean error (m), shares < 3 m and < 5 m, median / mean
    heading error (deg) and share < 5 deg (the paper's supervision-table columns)."""
    e, o = np.concatenate(errs), np.concatenate(oris)
    return {"slices": int(e.size), "median_err_m": float(np.median(e)), "share_lt3m": float(np.mean(e < 3.0)),
            "mean_err_m": float(np.mean(e)), "median_ori_deg": float(np.median(o)),
            "share_lt5m": float(np.mean(e < 5.0)), "mean_ori_deg": float(np.mean(o)),
            "share_ori_lt5deg": float(np.mean(o < 5.0))}


def slice_line(epoch: int, epochs: int, train_m: dict, val_m: dict, what: str = "slice") -> str:
    """The per-epoch line of the slice families (``what``: slice or camera error)."""
    line = f"epoch {epoch + 1}/{epochs}: loss {train_m.get('loss', float('nan')):.4f}"
    if val_m:
        line += (f"; val median {what} error {val_m['median_err_m']:.2f} m, < 3 m {100 * val_m['share_lt3m']:.1f} %, "
                 f"median heading error {val_m['median_ori_deg']:.1f} deg")
    return line


class Stepper:
    """How a family's :meth:`TrainingFamily.step` runs its forward and its update (the trainer
    sets ``family.stepper`` before the first step): :meth:`autocast` around the forward and the
    loss (``--amp``: bf16 / fp16 autocast; otherwise nothing), :meth:`update` for the backward
    (through a grad scaler with fp16), the gradients summed over the ranks
    (:func:`~slicecli.learned.distributed.sum_gradients`; nothing in one process) and the
    optimiser step. ``device``: the rank's device; ``amp``: the autocast dtype or None."""

    def __init__(self, device: str = "cpu", amp=None):
        self.device, self.amp, self.updates, self.scaler = str(device), amp, 0, None
        if amp is not None:
            import torch

            if amp == torch.float16:
                self.scaler = torch.amp.GradScaler("cuda")

    def autocast(self):
        return autocast(self.device, self.amp)

    def state_dict(self) -> dict:
        """What a checkpoint keeps of the stepper: the fp16 grad scaler's scale and growth
        tracker (``{}`` without a scaler), so a resumed run does not restart the scale at 2**16
        and skip steps finding it again."""
        return {"scaler": self.scaler.state_dict()} if self.scaler is not None else {}

    def load_state_dict(self, state: dict | None):
        """Restore :meth:`state_dict`'s output; a checkpoint without scaler state (fp32/bf16 runs,
        older files) leaves a fresh scaler."""
        if self.scaler is not None and (state or {}).get("scaler"):
            self.scaler.load_state_dict(state["scaler"])

    def update(self, model, optimizer, loss):
        """Backward of ``loss`` (this rank's share of the global batch's loss, see
        :mod:`slicecli.learned.distributed`; None: this rank had no samples in a step others
        had), the gradients summed over the ranks, one optimiser step (every rank the same)."""
        self.updates += 1
        if loss is not None:
            (self.scaler.scale(loss) if self.scaler is not None else loss).backward()
        sum_gradients(model)
        if self.scaler is not None:
            self.scaler.step(optimizer)
            self.scaler.update()
        else:
            optimizer.step()


class TrainingFamily:
    """What a model family brings to :func:`train` (subclass it).

    ``conf``: its training settings (with ``seed`` and ``epochs``; a dataclass stored as
    ``config["train"]`` by the default :meth:`checkpoint_config`; ``limit`` and ``val_limit`` for
    the default :meth:`load_records`); ``what``: the network's name in state-dict errors;
    ``bar_mean``: the progress bar shows the epoch's running mean loss (else the last step's);
    ``lr_per_step``: :meth:`lr_at` is asked before every step (else once per epoch).

    A trainer with other data and schedules (the retrieval encoder's: its own data and
    validation cities, a per-step learning rate, validation every few epochs, its own config
    and loss mean) overrides :meth:`load_records`, :meth:`checkpoint_config`, :meth:`lr_at`
    with ``lr_per_step``, :meth:`evaluate` (``{}`` on epochs without validation) and
    :meth:`train_metrics`.
    """

    conf = None
    what = "network"
    bar_mean = False
    lr_per_step = False
    stepper = Stepper()  # the trainer sets the run's own

    def global_batch(self) -> int | None:
        """The global batch that distributed training shards (panoramas, pairs, ...): every rank
        takes ``batch / world`` of each step; None: the family cannot train distributed."""
        return None

    def shard_step(self, step):
        """This rank's share of a global step (in a process group only): ``step[rank::world]``."""
        return shard(step)

    def prepare(self, records, step):
        """The CPU-side inputs of a (sharded) step, handed to :meth:`step` in its place: decoded
        and augmented images as numpy arrays. Runs in DataLoader worker processes with
        ``workers`` > 0, so it must depend on nothing but ``records`` and ``step`` (its seeded
        RNGs). By default the step itself (the family builds its inputs in :meth:`step`)."""
        return step

    def load_records(self, root, cities, split, val_split):
        """``(train records, validation records)``: the panoramas of the splits (first ``limit``
        / ``val_limit`` per city). A family with other training data overrides it."""
        return training_records(root, cities, split, val_split, self.conf.limit, self.conf.val_limit)

    def model_config(self) -> dict:
        """``config["model"]`` of the checkpoints."""
        raise NotImplementedError

    def data_config(self) -> dict:
        """Extra ``config["data"]`` entries (after the records' counts)."""
        return {}

    def checkpoint_config(self, root, cities: list, split, val_split, records, vset) -> dict:
        """The checkpoints' ``config``: by default ``model`` (:meth:`model_config`), ``train``
        (``conf`` as a dict) and ``data`` (the arguments of :func:`train`, the training records'
        and validation set's sizes, :meth:`data_config`). A family whose checkpoints have
        another layout builds its own."""
        return {"model": self.model_config(), "train": asdict(self.conf),
                "data": {"root": str(root), "cities": cities, "split": split, "val_split": val_split,
                         "panoramas": len(records), "val_panoramas": len(vset), **self.data_config()}}

    def build_model(self, device):
        """The network on ``device`` (built after the seed is set: its init draws from it)."""
        raise NotImplementedError

    def make_optimizer(self, model):
        raise NotImplementedError

    def lr_at(self, epoch: int, step: int | None = None) -> float:
        """The learning rate of ``epoch``, set on every parameter group before its first step;
        with ``lr_per_step`` the one of the epoch's step ``step`` (0, 1, ...), set before it."""
        raise NotImplementedError

    def validation_set(self, records) -> list:
        """Fixed inputs of the held-out records (built once)."""
        return []

    def steps_per_epoch(self, records) -> int:
        raise NotImplementedError

    def epoch_steps(self, records, epoch: int) -> list:
        """The steps of ``epoch`` (each handed to :meth:`step`)."""
        raise NotImplementedError

    def step(self, model, optimizer, records, step, device) -> dict | None:
        """One optimisation step on ``step`` (what :meth:`prepare` made of it): its loss terms
        (with ``loss``), or None when it had no samples. Forward under ``self.stepper.autocast()``,
        backward and update by ``self.stepper.update(model, optimizer, loss)``; in a process group
        the terms and the loss are this rank's shares (the trainer sums the terms over the ranks)."""
        raise NotImplementedError

    def train_metrics(self, model, terms: list) -> dict:
        """The epoch's training metrics from its steps' loss terms (``terms``: one dict per step
        that had samples, in step order): by default each term's mean (summed in step order;
        an epoch without any: {})."""
        sums = {}
        for t in terms:
            for k, v in t.items():
                sums[k] = sums.get(k, 0.0) + v
        return {k: v / max(len(terms), 1) for k, v in sums.items()}

    def evaluate(self, model, vset, device, epoch: int) -> dict:
        """Validation metrics after ``epoch`` ({}: none this epoch)."""
        raise NotImplementedError

    def epoch_metrics(self, model, epoch: int, train_m: dict, val_m: dict, seconds: float, steps: int):
        """``(metrics dict stored in the checkpoint, the epoch's line)``."""
        raise NotImplementedError


class PanoramaFamily(TrainingFamily):
    """A family whose steps are batches of ``conf.batch_panos`` training panoramas, each with its
    orientation noise, drawn by :func:`panorama_epoch` (both slice families)."""

    def global_batch(self):
        return self.conf.batch_panos

    def steps_per_epoch(self, records) -> int:
        return math.ceil(len(records) / self.conf.batch_panos)

    def epoch_steps(self, records, epoch: int) -> list:
        c = self.conf
        return panorama_epoch(c.seed, epoch, len(records), c.batch_panos, c.rotation_noise)


def set_lr(optimizer, lr: float):
    """``lr`` on every parameter group of ``optimizer``."""
    for gr in optimizer.param_groups:
        gr["lr"] = lr


def _to_shared(x):
    """numpy arrays -> torch tensors (no copy), so a worker hands them over in shared memory
    instead of pickling their bytes through a pipe (Slice-Loc: ~30 MB per panorama)."""
    import torch

    if isinstance(x, np.ndarray) and x.dtype != object:
        return _Shared(torch.from_numpy(np.ascontiguousarray(x)))
    if isinstance(x, dict):
        return {k: _to_shared(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_to_shared(v) for v in x)
    return x


def _from_shared(x):
    """The inverse of :func:`_to_shared`: the same numpy arrays (views of the shared tensors)."""
    if isinstance(x, _Shared):
        return x.tensor.numpy()
    if isinstance(x, dict):
        return {k: _from_shared(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_from_shared(v) for v in x)
    return x


class _Shared:
    """A numpy array in transit as a tensor (tagged: the family's own tensors stay tensors)."""

    def __init__(self, tensor):
        self.tensor = tensor


class _Prepared:
    """The epoch's sharded steps as a map-style dataset: item i is ``family.prepare(records, steps[i])``."""

    def __init__(self, family, records, steps):
        self.family, self.records, self.steps = family, records, steps

    def __len__(self):
        return len(self.steps)

    def __getitem__(self, i):
        return _to_shared(self.family.prepare(self.records, self.steps[i]))


def prepared_steps(family, records, steps, workers: int = 0):
    """The steps' :meth:`TrainingFamily.prepare` results in step order: in this process (``workers``
    0, or a family without its own ``prepare``), else in ``workers`` DataLoader worker processes
    (fork; each prepares whole steps, two ahead), so image decoding overlaps the training."""
    if not workers or type(family).prepare is TrainingFamily.prepare:
        return (family.prepare(records, s) for s in steps)
    from torch.utils.data import DataLoader

    return (_from_shared(x) for x in DataLoader(_Prepared(family, records, steps), batch_size=None, shuffle=False,
                                                num_workers=int(workers), collate_fn=_as_is,
                                                multiprocessing_context="fork", prefetch_factor=2))


def _as_is(x):
    """The DataLoader's per-item hook (in the worker): the item as it is (no default conversion)."""
    return x


def train(family: TrainingFamily, root, cities, split, val_split, out, *, ckpt=None, start_epoch: int = 0,
          threads=None, device: str = "cpu", progress: bool = True, console=None, amp=None, workers: int = 0) -> dict:
    """Run ``family`` (see the module doc); returns the last epoch's metrics. ``ckpt``: the
    checkpoint dict to resume from (read from ``out``), ``start_epoch`` the first epoch to run;
    ``amp``: ``bf16`` | ``fp16`` autocast (:func:`slicecli.learned.runtime.check_amp`) or None;
    ``workers``: DataLoader worker processes preparing the steps (:func:`prepared_steps`).

    Launched by torchrun (:mod:`slicecli.learned.distributed`), every rank runs this with the same
    arguments: each takes its share of every step, the gradients are summed over the ranks, and
    rank 0 alone validates, writes the checkpoints, prints and shows the progress bar."""
    with session(device) as dev:
        return _train(family, root, cities, split, val_split, out, ckpt=ckpt, start_epoch=start_epoch, threads=threads,
                      device=dev, progress=progress, console=console, amp=amp, workers=workers)


def _train(family, root, cities, split, val_split, out, *, ckpt, start_epoch, threads, device, progress, console,
           amp, workers) -> dict:
    from rich.console import Console

    from slicecli.learned.checkpoint import extract_state_dict, load_state_dict_strict
    from slicecli.learned.runtime import check_amp

    out = Path(out)
    conf = family.conf
    world, main = world_size(), is_main()
    if not main:
        console, progress = Console(quiet=True), False
    check_batch(family.global_batch(), type(family).__name__)
    family.stepper = Stepper(device, check_amp(amp, device))
    set_deterministic(conf.seed, threads, device)
    cities = list(cities)
    records, vrecords = family.load_records(root, cities, split, val_split)
    model = family.build_model(device)
    broadcast_parameters(model)
    optimizer = family.make_optimizer(model)
    history = []
    if ckpt is not None:
        load_state_dict_strict(model, extract_state_dict(ckpt, out), out, family.what)
        if ckpt.get("optimizer"):
            optimizer.load_state_dict(ckpt["optimizer"])
            family.stepper.load_state_dict(ckpt.get("stepper"))
        else:  # a stripped checkpoint (strip_checkpoint): weights only
            (console or training_progress(False, None)[1]).print(f"{out}: no optimizer state, resuming with a fresh optimizer")
        history = list((ckpt.get("metrics") or {}).get("history", []))
    vset = family.validation_set(vrecords) if vrecords and main else []
    config_d = family.checkpoint_config(root, cities, split, val_split, records, vset)
    bar, con = training_progress(progress, console)
    metrics = (ckpt or {}).get("metrics") or {}
    if start_epoch >= conf.epochs:
        return metrics
    steps = family.steps_per_epoch(records)
    saved = start_epoch - 1 if ckpt is not None else None
    try:
        if bar:
            bar.start()
            task = bar.add_task("train", total=(conf.epochs - start_epoch) * steps, info="")
        for epoch in range(start_epoch, conf.epochs):
            t0 = time.perf_counter()
            if not family.lr_per_step:
                set_lr(optimizer, family.lr_at(epoch))
            done, loss_sum = [], 0.0
            plan = family.epoch_steps(records, epoch)
            if world > 1:
                plan = [family.shard_step(s) for s in plan]
            for i, step in enumerate(prepared_steps(family, records, plan, workers)):
                if family.lr_per_step:
                    set_lr(optimizer, family.lr_at(epoch, i))
                terms = family.step(model, optimizer, records, step, device)
                if world > 1:
                    terms = sum_terms(terms)
                    if terms is not None and not family.stepper.updates:
                        raise SlicecliError(f"{type(family).__name__} does not update through its stepper "
                                            "(TrainingFamily.stepper.update): it cannot train distributed")
                if terms is not None:
                    done.append(terms)
                    loss_sum += terms["loss"]
                if bar:
                    info = f"epoch {epoch + 1}/{conf.epochs}"
                    if family.bar_mean and done:
                        info += f" loss {loss_sum / len(done):.3f}"
                    elif not family.bar_mean and terms is not None:
                        info += f" loss {terms['loss']:.3f}"
                    bar.update(task, advance=1, info=info)
            train_m = family.train_metrics(model, done)
            val_m = family.evaluate(model, vset, device, epoch) if main else {}
            m, line = family.epoch_metrics(model, epoch, train_m, val_m, time.perf_counter() - t0, len(done))
            if main:
                stepper_state = family.stepper.state_dict()  # {} unless fp16: checkpoints stay as they were
                metrics = end_epoch(out, model, optimizer, config_d, m, history, line, bar.console if bar else con,
                                    extra={"stepper": stepper_state} if stepper_state else None)
                saved = epoch
            else:
                metrics = m
    except RankLost as exc:
        last = (f"the last checkpoint {out} (epoch {saved + 1}) is intact" if main and saved is not None else
                f"rank 0's last checkpoint {out} is intact" if not main else "no checkpoint was written")
        raise RankLost(f"{exc}; {last}") from None
    finally:
        if bar:
            bar.stop()
    return metrics
