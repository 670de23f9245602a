"""The trainer of the learned retrieval encoder (``slicecli train retrieval``): the Sample4Geo
recipe on the network of :mod:`slicecli.retrieval.net`.

**Loss** (:func:`symmetric_infonce`). For a batch of B (panorama, positive tile) pairs the
logits are ``exp(logit_scale) * Q @ T.T`` (B x B); the loss is the mean of the query->tile and
tile->query cross-entropies against the diagonal, with label smoothing 0.1. ``logit_scale`` is
learnable, initialised to ``log(1 / 0.07)`` (CLIP, Sample4Geo) and clamped at ``log(100)``.

**Batches.** With ``gps_sampling`` (Sample4Geo's "GPS-sampling") a batch is built from a seeded
random seed query plus its geographically nearest training queries, so each batch holds
neighbouring places whose tiles overlap: hard negatives. A batch never holds two queries
with the same positive tile (that would be a false negative on the diagonal's row).

**Augmentation** (training only, seeded per epoch and sample), both views changed together so
the pair stays a true match: a horizontal flip of the tile with the panorama mirrored (azimuth
``a -> -a`` in both), and, with ``rot90``, a rotation of the tile by ``k * 90`` deg clockwise
with the panorama rolled by ``k * W / 4`` columns (azimuth ``a -> a + 90 k`` in both; exact on a
square pixel grid, the camera stays in the tile). Optional brightness / contrast jitter per view.

**Data handling.** Every image is decoded and resized ONCE at start-up to uint8 arrays
(:func:`load_images`; the same resize the encoder uses at inference), so an epoch never decodes
a PNG. Validation: every ``val_every`` epochs (and the last) R@1/5/10/1% of the held-out split's
queries against ALL tiles of the city's ``satellite_list.txt`` (also tiles positive for no
query), computed by :mod:`slicecli.retrieval.metrics` as ``slicecli retrieve`` does; the same
numbers on the training queries show over-fitting.

**Loop.** :class:`RetrievalFamily` runs on the learned models' one training loop
(:func:`slicecli.learned.trainer.train`: resume, seeded epochs, progress, validation hook,
checkpoints). Deterministic on the CPU: seeded init, ``torch.use_deterministic_algorithms(True)``,
per-epoch RNGs ``(seed, epoch)`` (so ``--resume`` gives the uninterrupted run's result), plain
loops. A checkpoint (:mod:`slicecli.retrieval.net` describes its format) is written atomically
after every epoch with config and metrics.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.learned.checkpoint import extract_state_dict, load_state_dict_strict, read_checkpoint
from slicecli.learned.distributed import gather_rows, rank, shard, world_size
from slicecli.learned.runtime import imagenet_tensor
from slicecli.learned.trainer import Stepper, TrainingFamily, n_parameters
from slicecli.learned.trainer import train as train_loop
from slicecli.models.catalog import resolve_weights
from slicecli.retrieval.batches import dss_batches, gps_neighbours, hard_tiles, make_batches
from slicecli.retrieval.imageio import load_images
from slicecli.retrieval.net import KIND, RetrievalNetConf, embed, make_conf, make_model


# --------------------------------------------------------------------------------------------
# augmentation, loss, batches, schedule

def augment_pair(pano: np.ndarray, tile: np.ndarray, conf: RetrievalNetConf, rng) -> tuple:
    """A consistently augmented (panorama (H, W, 3), tile (T, T, 3)) uint8 pair.

    Flip: tile mirrored left-right (x -> T-1-x: azimuth a -> -a about north) and the panorama
    mirrored (column u -> W-1-u; its centre column looks north, so also a -> -a). Rotation by
    k * 90 deg clockwise: tile ``rot90(k=-k)`` (north goes to east: a -> a + 90 k) and the
    panorama rolled right by k * W/4 columns (the content at azimuth a moves to a + 90 k).
    """
    if conf.flip and rng.random() < 0.5:
        pano, tile = pano[:, ::-1], tile[:, ::-1]
    if conf.rot90:
        k = int(rng.integers(0, 4))
        if k:
            W = pano.shape[1]
            if W % 4:
                raise SlicecliError(f"retrieval: rot90 needs a panorama width divisible by 4, got {W}")
            tile = np.rot90(tile, k=-k)
            pano = np.roll(pano, k * W // 4, axis=1)
    if conf.jitter > 0:  # each view on its own: the two cameras differ in exposure
        pano, tile = jitter(pano, conf.jitter, rng), jitter(tile, conf.jitter, rng)
    return np.ascontiguousarray(pano), np.ascontiguousarray(tile)


def jitter(img: np.ndarray, amount: float, rng) -> np.ndarray:
    """uint8 ``img`` with brightness and contrast scaled by 1 +- ``amount`` (two uniform draws)."""
    b = 1.0 + rng.uniform(-amount, amount)
    c = 1.0 + rng.uniform(-amount, amount)
    f = img.astype(np.float32)
    m = f.mean()
    return np.clip((f - m) * c + m * b, 0, 255).astype(np.uint8)


def augment_tile(tile: np.ndarray, conf: RetrievalNetConf, rng) -> np.ndarray:
    """An extra negative tile (T, T, 3) augmented as a pair's tile is (flip, k * 90 deg, jitter), so
    that no augmentation tells a negative from a positive."""
    if conf.flip and rng.random() < 0.5:
        tile = tile[:, ::-1]
    if conf.rot90:
        tile = np.rot90(tile, k=-int(rng.integers(0, 4)))
    if conf.jitter > 0:
        tile = jitter(tile, conf.jitter, rng)
    return np.ascontiguousarray(tile)


def symmetric_infonce(q, t, logit_scale, label_smoothing: float = 0.1, extra=None):
    """Sample4Geo / CLIP loss. q, t: (B, D) L2-normalised; logit_scale: scalar tensor (log of the
    inverse temperature, clamped at log 100). Returns the mean of the two cross-entropies of
    ``exp(logit_scale) q t^T`` (rows: query->tile; columns: tile->query) against the diagonal.
    ``extra`` (E, D): tiles that are negatives of every query, appended to the query->tile rows
    (B x (B + E)); the tile->query direction has no query for them and stays B x B."""
    import torch

    F = torch.nn.functional
    scale = logit_scale.clamp(max=math.log(100.0)).exp()
    logits = scale * (q @ t.T)
    target = torch.arange(len(q), device=q.device)
    rows = logits if extra is None or not len(extra) else torch.cat([logits, scale * (q @ extra.T)], dim=1)
    return 0.5 * (F.cross_entropy(rows, target, label_smoothing=label_smoothing)
                  + F.cross_entropy(logits.T, target, label_smoothing=label_smoothing))


def lr_at(conf: RetrievalNetConf, step: int, steps_per_epoch: int) -> float:
    """Linear warm-up over ``warmup_epochs``, then cosine from ``lr`` to ``lr_min_frac * lr``."""
    total = max(1, conf.epochs * steps_per_epoch)
    warm = conf.warmup_epochs * steps_per_epoch
    if step < warm:
        return conf.lr * (step + 1) / warm
    f = 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total - warm))))
    return conf.lr * (conf.lr_min_frac + (1.0 - conf.lr_min_frac) * f)


def train_step(model, optimizer, panos, tiles, conf: RetrievalNetConf, stepper: Stepper | None = None,
               extra=None) -> float:
    """One AdamW step on uint8 batches panos (B, H, W, 3), tiles (B, T, T, 3) and the extra
    negative tiles ``extra`` (E, T, T, 3) or None; returns the loss. ``stepper``: autocast and
    update (default plain fp32 backward and step)."""
    stepper = stepper or Stepper()
    model.train()
    optimizer.zero_grad(set_to_none=True)
    with stepper.autocast():
        q = model(imagenet_tensor(panos), "pano")  # pano first, as before extras: the same gradient sums
        if extra is not None and len(extra):  # one tile forward: GroupNorm is per image, so this is exact
            t_all = model(imagenet_tensor(np.concatenate([tiles, extra])), "tile")
            t, e = t_all[:len(tiles)], t_all[len(tiles):]
        else:
            t, e = model(imagenet_tensor(tiles), "tile"), None
        loss = symmetric_infonce(q, t, model.logit_scale, conf.label_smoothing, extra=e)
    stepper.update(model, optimizer, loss)
    return float(loss.detach())


def shared_step(model, optimizer, panos, tiles, n: int, conf: RetrievalNetConf, stepper: Stepper) -> float:
    """:func:`train_step` of a process group: this rank embeds its share of the step's ``n`` pairs
    (``panos`` / ``tiles``, the rows :func:`~slicecli.learned.distributed.shard` gives it; None:
    none), the embeddings of all ranks are gathered (the others' detached) and every rank computes
    the whole step's loss, its gradient reaching this rank's rows only, the logit scale's on rank 0
    only: the sum of the ranks' gradients is the one-process gradient of the step. Returns this
    rank's share of the loss (the loss / world size)."""
    import torch

    w = world_size()
    counts = [len(range(k, n, w)) for k in range(w)]
    model.train()
    optimizer.zero_grad(set_to_none=True)
    own = panos is not None
    dev = model.logit_scale.device
    with stepper.autocast():
        q = model(imagenet_tensor(panos).to(dev), "pano") if own else torch.zeros((0, conf.dim), device=dev)
        t = model(imagenet_tensor(tiles).to(dev), "tile") if own else torch.zeros((0, conf.dim), device=dev)
        q, t = gather_rows(q, counts), gather_rows(t.to(q.dtype), counts)
        scale = model.logit_scale if rank() == 0 else model.logit_scale.detach()
        loss = symmetric_infonce(q, t, scale, conf.label_smoothing)
    stepper.update(model, optimizer, loss if own or rank() == 0 else None)
    return float(loss.detach()) / w


# --------------------------------------------------------------------------------------------
# data

@dataclass
class RetrievalData:
    """Pre-resized images of one training or validation set: ``panos`` (N, H, W, 3) and the index
    of each query's positive in ``tiles`` (M, T, T, 3, all tiles of its city; several cities are
    concatenated), ``semi`` (N, 3) semi-positive indices (-1 = none), ``xy`` (N, 2) query
    positions (m, local equirectangular; cities are set 1e7 m apart), ``query_ids``."""

    panos: np.ndarray
    positive: np.ndarray
    semi: np.ndarray
    xy: np.ndarray
    query_ids: list
    tiles: np.ndarray | None = None
    n_tiles: int = 0
    cities: list = field(default_factory=list)


def read_queries(root, cities, split, limit=None):
    """[(city, queries, tile names, tile paths)] of ``split`` for each city (any layout), first
    ``limit`` queries each."""
    from slicecli.datasets import read_split, tile_ids

    out = []
    for city in cities:
        sp = read_split(root, city, split)
        qs = sp.queries[:limit] if limit else sp.queries
        if not qs:
            raise SlicecliError("no usable query in the split", path=sp.path)
        names, paths = tile_ids(root, city)[:2]
        out.append((city, qs, list(names), list(paths)))
    return out


def build_data(root, cities, split, conf: RetrievalNetConf, *, limit=None, tile_cache=None, progress=True):
    """:class:`RetrievalData` for ``split``; ``tile_cache`` {city: (names, resized tiles)} shares
    the decoded tiles between the training and validation sets."""
    root = Path(root)
    tile_cache = {} if tile_cache is None else tile_cache
    panos, pos, semi, xy, qids, tiles, offset = [], [], [], [], [], [], 0
    for ci, (city, qs, names, paths) in enumerate(read_queries(root, cities, split, limit)):
        if city not in tile_cache:
            tile_cache[city] = (names, load_images(paths,
                                                   (conf.tile_size, conf.tile_size), desc=f"{city}: tiles",
                                                   progress=progress))
        names, timgs = tile_cache[city]
        where = {n: i for i, n in enumerate(names)}
        lst = root / "splits" / city / "satellite_list.txt"
        for q in qs:
            if q.positive.name not in where:
                raise SlicecliError(f"positive tile {q.positive.name} of query {q.query_id} is not in {lst}",
                                    line=q.line)
        panos.append(load_images([q.pano_path for q in qs], conf.pano_size, desc=f"{city}: panoramas",
                                 progress=progress))
        pos.append(np.array([where[q.positive.name] + offset for q in qs], np.int64))
        semi.append(np.array([[where[t.name] + offset if t.name in where else -1 for t in q.semi_positives[:3]]
                              + [-1] * (3 - len(q.semi_positives[:3])) for q in qs], np.int64))
        lat = np.array([q.lat for q in qs])
        lon = np.array([q.lon for q in qs])
        lat0 = float(np.mean(lat))
        xy.append(np.stack([(lon - lon.mean()) * 111195.0 * math.cos(math.radians(lat0)),
                            (lat - lat0) * 111195.0 + 1e7 * ci], axis=1))
        qids += [q.query_id for q in qs]
        tiles.append(timgs)
        offset += len(names)
    return RetrievalData(np.concatenate(panos), np.concatenate(pos), np.concatenate(semi), np.concatenate(xy), qids,
                         np.concatenate(tiles) if len(tiles) > 1 else tiles[0], offset, list(cities))


def fit_subset(data: RetrievalData, n) -> RetrievalData:
    """``n`` evenly spaced queries of ``data`` (all its tiles); ``data`` itself if n is None or >= its size."""
    if n is None or n >= len(data.panos):
        return data
    idx = np.unique(np.linspace(0, len(data.panos) - 1, max(1, int(n))).round().astype(np.int64))
    return RetrievalData(data.panos[idx], data.positive[idx], data.semi[idx], data.xy[idx],
                         [data.query_ids[i] for i in idx], data.tiles, data.n_tiles, list(data.cities))


def evaluate(model, data: RetrievalData, t_emb=None) -> tuple:
    """(metrics, tile embeddings): R@1/5/10/1% and hit rate (percent) of ``data``'s queries
    against all its tiles, as :mod:`slicecli.retrieval.metrics` computes them."""
    from slicecli.retrieval.metrics import positive_ranks, recall_metrics

    if t_emb is None:
        t_emb = embed(model, data.tiles, view="tile")
    q_emb = embed(model, data.panos, view="pano")
    rank, rank_hit = positive_ranks(q_emb, t_emb, data.positive, data.semi)
    m = recall_metrics(rank, rank_hit, len(t_emb))
    m["median_rank"] = float(np.median(rank))
    return m, t_emb


# --------------------------------------------------------------------------------------------
# training: the retrieval family on the one loop (slicecli.learned.trainer.train)

def check_cities(root: Path, cities) -> None:
    """Refuses a city without its directory under ``root``."""
    for city in cities:
        if not (root / city).is_dir():
            raise SlicecliError(f"no city directory {city}", path=root)


class RetrievalFamily(TrainingFamily):
    """The retrieval encoder on :func:`slicecli.learned.trainer.train` (its hooks; resume,
    seeding, progress, checkpoints and the epoch loop are the trainer's).

    Data (:meth:`load_records`): the pre-resized training set and the validation set of
    ``val_split`` on the training cities, or on ``val_cities`` under ``val_root``. Steps: the
    seeded index batches of :func:`make_batches`, epoch e's from ``rng(seed, e)``, step s's
    augmentation from ``rng(seed, e, 1, s)``, so any epoch can be rebuilt without replaying
    earlier ones (``--resume`` equals the uninterrupted run). Learning rate: :func:`lr_at`
    before every step, over the steps per epoch that epoch 0's batches fix. Validation every
    ``val_every`` epochs and after the last; the checkpoint's config is ``kind`` / ``model`` /
    ``data`` (the format :mod:`slicecli.retrieval.net` reads)."""

    what = "retrieval encoder"
    lr_per_step = True

    def __init__(self, conf: RetrievalNetConf, *, val_root=None, val_cities=None, progress=True, console=None):
        self.conf, self.progress, self.console = conf, progress, console
        self.val_root = Path(val_root) if val_root else None
        self.val_cities = list(val_cities or [])
        self.train = self.near = self.first = self.model = None
        self.fit_m = {}

    def load_records(self, root, cities, split, val_split):
        """``(training RetrievalData, validation RetrievalData or None)``, decoded and resized once
        (:func:`build_data`; the training and validation sets of one city share its tiles). The
        cities are checked and the network built once, with its ``init`` weights (a non-runnable
        config or a checkpoint of another network is refused before minutes of image decoding)."""
        conf, progress = self.conf, self.progress
        root = Path(root)
        val_root = self.val_root or root
        check_cities(root, cities)
        check_cities(val_root, self.val_cities)
        if conf.dss_extra and world_size() > 1:
            raise SlicecliError("retrieval: dss_extra > 0 trains in one process only (the extra tiles are not sharded)")
        self.load_init(make_model(conf))
        t_load = time.perf_counter()
        cache = {}
        self.train = build_data(root, cities, split, conf, limit=conf.limit, tile_cache=cache, progress=progress)
        val = None
        if val_split and str(val_split).lower() != "none":
            if self.val_cities:
                val = build_data(val_root, self.val_cities, val_split, conf, limit=conf.val_limit, progress=progress)
            else:
                val = build_data(root, cities, val_split, conf, limit=conf.val_limit, tile_cache=cache,
                                 progress=progress)
        self.console.print(f"loaded {len(self.train.panos)} training panoramas, {len(val.panos) if val else 0} "
                           f"validation panoramas, {self.train.n_tiles} tiles in {time.perf_counter() - t_load:.0f} s")
        return self.train, val

    def checkpoint_config(self, root, cities, split, val_split, records, vset):
        """``kind`` (:data:`~slicecli.retrieval.net.KIND`), ``model`` (the whole conf, training
        settings included) and ``data`` (with the validation cities when they are others)."""
        val_cities = self.val_cities
        return {"kind": KIND, "model": self.conf.to_dict(),
                "data": {"root": str(Path(root)), "cities": list(cities), "split": split, "val_split": val_split,
                         **({"val_root": str(self.val_root or Path(root)), "val_cities": val_cities}
                            if val_cities else {}),
                         "panoramas": len(records.panos), "val_panoramas": len(vset.panos) if vset else 0,
                         "tiles": int(records.n_tiles)}}

    def build_model(self, device):
        """The encoder, seeded anew (``torch.manual_seed(seed)``: :meth:`load_records` built one),
        with ``init``'s weights where given (strict: the same network)."""
        import torch

        torch.manual_seed(int(self.conf.seed))
        self.model = self.load_init(make_model(self.conf))  # DSS mines with the model as it stands at an epoch's start
        return self.model

    def load_init(self, model):
        """``model`` with the weights of ``init`` (if set), loaded strictly."""
        if self.conf.init:
            path = resolve_weights(self.conf.init)
            if not Path(path).is_file():
                raise SlicecliError("init: no such retrieval checkpoint (a path or a shipped model's name)", path=path)
            load_state_dict_strict(model, extract_state_dict(read_checkpoint(path), path), path, self.what)
        return model

    def make_optimizer(self, model):
        import torch

        return torch.optim.AdamW(model.parameters(), lr=self.conf.lr, weight_decay=self.conf.weight_decay)

    def validation_set(self, records):
        """The validation :class:`RetrievalData` itself."""
        return records

    def _semi(self, records):
        return records.semi if self.conf.exclude_semi else None

    def _batches(self, records, epoch: int) -> tuple:
        """``(batches, extras)`` of ``epoch``: GPS (or random) batches, or with ``dss_start`` <=
        ``epoch`` DSS batches mined by the current model (:meth:`mine`)."""
        c = self.conf
        rng = np.random.default_rng([int(c.seed), epoch])
        if c.dss_start is None or epoch < c.dss_start:
            b = self._gps_batches(records, rng)
            return b, [[] for _ in b]
        return dss_batches(len(records.panos), c.batch_size, rng, positives=records.positive, hard=self.mine(records),
                           select=c.dss_select, semi=self._semi(records), extra=c.dss_extra)

    def mine(self, records) -> np.ndarray:
        """(n, dss_range) the training tiles the current model finds most similar to each training
        panorama, never its positive or semi-positives (:func:`hard_tiles`; no augmentation)."""
        t0 = time.perf_counter()
        q = embed(self.model, records.panos, view="pano")
        t = embed(self.model, records.tiles, view="tile")
        hard = hard_tiles(q, t, records.positive, records.semi, self.conf.dss_range)
        self.console.print(f"mined {hard.shape[1]} hard tiles for each of {len(q)} panoramas among {len(t)} tiles "
                           f"in {time.perf_counter() - t0:.0f} s")
        return hard

    def steps_per_epoch(self, records) -> int:
        """The number of epoch 0's GPS (or random) batches (its RNG is ``(seed, 0)``): the
        schedule's steps per epoch, also under DSS (so a resumed run keeps the schedule).
        Computes the GPS neighbours once (with ``gps_sampling``)."""
        if self.first is None:
            c = self.conf
            self.near = gps_neighbours(records.xy, c.gps_neighbours) if c.gps_sampling and c.gps_neighbours > 0 else None
            self.first = self._gps_batches(records, np.random.default_rng([int(c.seed), 0]))
        return len(self.first)

    def _gps_batches(self, records, rng) -> list:
        """:func:`make_batches` of the training records (GPS neighbours once :meth:`steps_per_epoch` ran)."""
        c = self.conf
        return make_batches(len(records.panos), c.batch_size, rng, positives=records.positive, near=self.near,
                            semi=self._semi(records))

    def lr_at(self, epoch, step=None):
        """:func:`lr_at` of the run's step ``epoch * steps per epoch + step``."""
        n = len(self.first)
        return lr_at(self.conf, epoch * n + step, n)

    def epoch_steps(self, records, epoch):
        """``(epoch, s, query indices, extra tile indices)`` per step ``s`` of ``epoch``."""
        c = self.conf
        if epoch == 0 and (c.dss_start is None or c.dss_start > 0):
            batches, extras = self.first, [[] for _ in self.first]
        else:
            batches, extras = self._batches(records, epoch)
        return [(epoch, s, idx, ex) for s, (idx, ex) in enumerate(zip(batches, extras))]

    def global_batch(self):
        return self.conf.batch_size

    def shard_step(self, step):
        """The whole step: :meth:`prepare` draws every pair's augmentation in order (one RNG per
        step) and keeps this rank's share."""
        return step

    def prepare(self, records, step):
        """Augmentation (``rng(seed, epoch, 1, s)``, drawn for every pair of the step in order):
        ``(panoramas, tiles, pairs in the step)`` of this rank's share (None, None: no pair here)."""
        epoch, s, idx, ex = step
        conf = self.conf
        arng = np.random.default_rng([int(conf.seed), epoch, 1, s])
        pairs = shard([augment_pair(records.panos[i], records.tiles[records.positive[i]], conf, arng) for i in idx])
        extra = np.stack([augment_tile(records.tiles[t], conf, arng) for t in ex]) if ex else None
        if not pairs:
            return None, None, len(idx), None
        return np.stack([p for p, _ in pairs]), np.stack([t for _, t in pairs]), len(idx), extra

    def step(self, model, optimizer, records, step, device):
        """One AdamW step on the prepared pairs: ``{"loss": loss}`` (this rank's share in a group)."""
        panos, tiles, n, extra = step
        if world_size() == 1:
            return {"loss": train_step(model, optimizer, panos, tiles, self.conf, self.stepper, extra=extra)}
        return {"loss": shared_step(model, optimizer, panos, tiles, n, self.conf, self.stepper)}

    def train_metrics(self, model, terms):
        """``loss`` (``np.mean`` of the steps' losses), ``steps`` and the temperature's inverse ``logit_scale``."""
        losses = [t["loss"] for t in terms]
        return {"loss": float(np.mean(losses)) if losses else float("nan"), "steps": len(losses),
                "logit_scale": float(model.logit_scale.detach().exp())}

    def evaluate(self, model, vset, device, epoch):
        """R@k of the validation set every ``val_every`` epochs and after the last (else, or
        without a validation set, {}); the same of the training set (``fit_limit`` queries) are
        kept in ``fit_m`` for :meth:`epoch_metrics`."""
        conf, train = self.conf, self.train
        self.fit_m = {}
        if not vset or not ((epoch + 1) % conf.val_every == 0 or epoch + 1 == conf.epochs):
            return {}
        val_m, t_emb = evaluate(model, vset)
        self.fit_m, _ = evaluate(model, fit_subset(train, conf.fit_limit), t_emb if train.tiles is vset.tiles else None)
        return val_m

    def epoch_metrics(self, model, epoch, train_m, val_m, seconds, steps):
        fit_m, conf = self.fit_m, self.conf
        metrics = {"epoch": epoch, "train": {**train_m, **{f"fit_{k}": v for k, v in fit_m.items()}},
                   "val": val_m, "seconds": seconds, "parameters": n_parameters(model)}
        line = f"epoch {epoch + 1}/{conf.epochs}: loss {train_m['loss']:.4f}"
        if val_m:
            line += (f"; val R@1 {val_m['R@1']:.2f} R@5 {val_m['R@5']:.2f} R@10 {val_m['R@10']:.2f} "
                     f"R@1% {val_m['R@1%']:.2f} (of {val_m['tiles']} tiles); train R@1 {fit_m['R@1']:.2f} "
                     f"R@1% {fit_m['R@1%']:.2f}")
        return metrics, line


def main(root, cities, split, val_split, out, *, config="tiny", sets=None, resume=False, threads=None,
         progress=True, console=None, val_root=None, val_cities=None, amp=None, workers=0) -> dict:
    """Train (or continue) the retrieval encoder; returns the last epoch's metrics.

    Validation runs on ``val_split`` of the training ``cities``, or, with ``val_cities``, of
    those cities under ``val_root`` (default ``root``): a city the model never trains on.

    With ``resume`` the checkpoint ``out``'s config wins (only ``epochs`` may be raised)."""
    from rich.console import Console

    sets = dict(sets or {})
    ckpt = None
    if resume:
        if not Path(out).exists():
            raise SlicecliError("--resume: no checkpoint to resume from", path=out)
        ckpt = read_checkpoint(out)
        cfg = ckpt.get("config") or {}
        if cfg.get("kind") != KIND:
            raise SlicecliError("--resume: not a retrieval-encoder checkpoint", path=out)
        d = dict(cfg["model"])
        if "epochs" in sets:
            d["epochs"] = sets["epochs"]
        conf = RetrievalNetConf.from_dict(d)
        start_epoch = int(ckpt.get("epoch", -1)) + 1
    else:
        conf = make_conf(config, sets)
        start_epoch = 0
    con = console or Console(stderr=True, highlight=False, soft_wrap=True)
    family = RetrievalFamily(conf, val_root=val_root, val_cities=val_cities, progress=progress, console=con)
    return train_loop(family, root, cities, split, val_split, out, ckpt=ckpt, start_epoch=start_epoch,
                      threads=threads, progress=progress, console=con, amp=amp, workers=workers)
