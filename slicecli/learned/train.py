"""Stage: train the slice network (``slicecli train slice``).

Data: every panorama of the training split(s) with its positive tile; per epoch ``e`` a seeded
RNG ``(seed, e)`` draws the panorama order, each panorama's orientation noise (a roll of
``U(+-rotation_noise)`` deg, as ``slicecli localize`` simulates it) and every slice's tile shift
(``+-shift_frac`` of the tile); the ``n`` slices come from :func:`slicecli.slicing.make_slices`
and each sees the tile rotated to the reference direction (frame: :mod:`slicecli.learned.data`).
Targets: the slice's **scene position** from depth (default, the paper's) or the **camera
position** (``supervision = camera``, the ablation), and its viewing azimuth.

Losses (weights are config), per sample, averaged over the batch:

* heatmap: cross-entropy of ``softmax(heatmap)`` against a Gaussian of ``sigma_px`` output px
  around the target, normalised over the grid;
* InfoNCE per matching level: the cosine similarity (/ ``nce_temperature``) at the target cell
  in the target's orientation bin against every other cell of that bin;
* orientation: ``1 - cos(pred - target)`` of the normalised (cos, sin) field around the
  target pixel (weights: a normalised Gaussian of ``ori_sigma_px``).

A sample whose target falls outside the tile contributes nothing.

Validation (per epoch, on a held-out split): the estimator's own inference path on each
panorama with the orientation noise ``localize --seed val_seed`` would use; metrics are the
median slice scene-position error (m, against depth truth at full slice size, as localize
computes it), the share below 3 m, and the median camera-heading error (deg).

Deterministic on the CPU (on CUDA: seeded, not bitwise reproducible): seeded init (``torch.manual_seed``), deterministic algorithms, plain
loops (no DataLoader workers). A checkpoint is written atomically after every epoch;
``resume`` continues from it (per-epoch RNGs make the result equal to an uninterrupted run).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from slicecli.errors import SlicecliError


@dataclass
class TrainConf:
    """Training settings (units: deg, px, m)."""

    supervision: str = "scene"  # scene | camera
    epochs: int = 10
    batch_panos: int = 2  # panoramas per step; a step sees their n slices each
    lr: float = 2e-3  # AdamW, cosine decay over `epochs`
    weight_decay: float = 1e-4
    sigma_px: float = 2.0  # heatmap target Gaussian, output px
    w_heatmap: float = 1.0
    w_nce: float = 0.2
    w_ori: float = 1.0
    ori_sigma_px: float = 4.0  # orientation loss weights: Gaussian around the target, output px
    nce_temperature: float = 0.1
    rotation_noise: float = 45.0  # +- deg, training augmentation and validation prior
    shift_frac: float = 0.25  # tile shift within +- this share of the tile side
    slices: int = 12
    hfov: float = 90.0
    vfov: float = 90.0
    pitch: float = 30.0
    scene_window_m: float | None = 20.0
    scene_size: int = 256  # slice side (px) at which training scene targets are averaged
    seed: int = 0
    val_seed: int = 0  # validation orientation noise: as `slicecli localize --seed`
    limit: int | None = None  # first N training panoramas per city (quick runs)
    val_limit: int | None = None

    def __post_init__(self):
        if self.supervision not in ("scene", "camera"):
            raise SlicecliError(f"train: supervision must be scene or camera, got {self.supervision!r}")
        if self.epochs < 1 or self.batch_panos < 1:
            raise SlicecliError("train: epochs and batch_panos must be >= 1")
        if not 0 <= self.shift_frac < 0.5:
            raise SlicecliError(f"train: shift_frac must be in [0, 0.5), got {self.shift_frac}")

    def slicing(self):
        from slicecli.slicing import SliceConf

        return SliceConf(n=self.slices, hfov=self.hfov, vfov=self.vfov, pitch=self.pitch, window_m=self.scene_window_m)


def split_overrides(sets: dict):
    """``--set`` pairs -> (model overrides, train overrides); unknown keys are errors."""
    from dataclasses import fields

    from slicecli.learned.model import SliceNetConf

    mk = {f.name for f in fields(SliceNetConf)} - {"name"}
    tk = {f.name for f in fields(TrainConf)}
    unknown = sorted(set(sets) - mk - tk)
    if unknown:
        raise SlicecliError(f"unknown train setting(s) {', '.join(unknown)}; known: {', '.join(sorted(mk | tk))}")
    return {k: v for k, v in sets.items() if k in mk}, {k: v for k, v in sets.items() if k in tk}


# --------------------------------------------------------------------------------------------
# losses
def gaussian_targets(target, H: int, W: int, sigma: float):
    """target (B, 2) output px (col, row) -> (B, H, W) Gaussians normalised to sum 1."""
    import torch

    ys = torch.arange(H, dtype=torch.float32, device=target.device).view(1, H, 1)
    xs = torch.arange(W, dtype=torch.float32, device=target.device).view(1, 1, W)
    t = target.float()
    g = torch.exp(-((xs - t[:, 0, None, None]) ** 2 + (ys - t[:, 1, None, None]) ** 2) / (2.0 * sigma ** 2))
    return g / g.sum(dim=(1, 2), keepdim=True).clamp_min(1e-12)


def compute_losses(out: dict, target, azimuth, conf: TrainConf, net):
    """Loss terms of one batch.

    out: SliceNet outputs; target (B, 2) output px (float tensor); azimuth (B,) deg (rotated
    frame). Returns ``(total, {name: float})``; samples with a target outside the grid are
    left out (all out: a zero loss that still has a graph).
    """
    import torch
    import torch.nn.functional as F

    hm = out["heatmap"]
    B, H, W = hm.shape
    valid = (target[:, 0] >= 0) & (target[:, 0] <= W - 1) & (target[:, 1] >= 0) & (target[:, 1] <= H - 1)
    w = valid.float() / valid.float().sum().clamp_min(1.0)
    logp = F.log_softmax(hm.reshape(B, -1), dim=1)
    g = gaussian_targets(target.clamp(0, W - 1), H, W, conf.sigma_px).reshape(B, -1)
    l_hm = -(g * logp).sum(dim=1)
    K = net.orientation_bins
    k_t = torch.round(azimuth / (360.0 / K)).long() % K
    l_nce = torch.zeros(B, device=hm.device)
    for m in out["matching"]:
        h, ww = m.shape[-2:]
        # the target's cell at this level (pixel-centre aligned like the resize)
        c = ((target[:, 0] + 0.5) * ww / W - 0.5).round().long().clamp(0, ww - 1)
        r = ((target[:, 1] + 0.5) * h / H - 0.5).round().long().clamp(0, h - 1)
        logits = m[torch.arange(B, device=hm.device), k_t].reshape(B, -1) / conf.nce_temperature
        l_nce = l_nce + F.cross_entropy(logits, r * ww + c, reduction="none")
    l_nce = l_nce / len(out["matching"])
    # orientation: around the target, Gaussian-weighted (ori_sigma_px), not at one pixel: the
    # field is read at the argmax, which lands near the target, rarely on it
    o = F.normalize(out["orientation"], dim=1)
    a = torch.deg2rad(azimuth.float())
    cos_d = o[:, 0] * torch.cos(a)[:, None, None] + o[:, 1] * torch.sin(a)[:, None, None]
    g_o = gaussian_targets(target.clamp(0, W - 1), H, W, conf.ori_sigma_px)
    l_ori = (g_o * (1.0 - cos_d)).sum(dim=(1, 2))
    total = (w * (conf.w_heatmap * l_hm + conf.w_nce * l_nce + conf.w_ori * l_ori)).sum()
    terms = {k: float((w * v).sum().detach()) for k, v in (("heatmap", l_hm), ("nce", l_nce), ("ori", l_ori))}
    return total, terms


def batch_tensors(samples):
    """Concatenate :func:`pano_samples` dicts -> (slices, tiles, target, azimuth) tensors."""
    import torch

    from slicecli.learned.data import image_tensor

    slices = image_tensor(np.concatenate([s["slices"] for s in samples]))
    tiles = image_tensor(np.concatenate([s["tiles"] for s in samples]))
    target = torch.from_numpy(np.concatenate([s["target"] for s in samples])).float()
    az = torch.from_numpy(np.concatenate([s["azimuth"] for s in samples])).float()
    return slices, tiles, target, az


def train_step(model, optimizer, batch, conf: TrainConf):
    """One optimisation step on ``batch`` = (slices, tiles, target, azimuth); returns the terms."""
    dev = next(model.parameters()).device
    slices, tiles, target, az = (t.to(dev) for t in batch)
    model.train()
    optimizer.zero_grad(set_to_none=True)
    out = model(slices, tiles)
    loss, terms = compute_losses(out, target, az, conf, model.conf)
    loss.backward()
    optimizer.step()
    terms["loss"] = float(loss.detach())
    return terms


def set_deterministic(seed: int, threads: int | None = None, device: str = "cpu"):
    """Seeded and bitwise reproducible on the CPU. On CUDA only seeded: some kernels used here
    (bilinear upsampling's backward) have no deterministic CUDA version, so warn instead."""
    import torch

    if threads:
        torch.set_num_threads(int(threads))
    torch.manual_seed(int(seed))
    torch.use_deterministic_algorithms(True, warn_only=not str(device).startswith("cpu"))


def make_optimizer(model, conf: TrainConf):
    import torch

    return torch.optim.AdamW(model.parameters(), lr=conf.lr, weight_decay=conf.weight_decay)


def lr_at(conf: TrainConf, epoch: int) -> float:
    """Cosine decay from ``lr`` (epoch 0) towards 5 % of it (last epoch)."""
    f = 0.5 * (1.0 + math.cos(math.pi * epoch / max(conf.epochs, 1)))
    return conf.lr * (0.05 + 0.95 * f)


# --------------------------------------------------------------------------------------------
# validation
def validation_set(records, conf: TrainConf, net):
    """Fixed inputs of the held-out panoramas: per panorama the estimator's inputs and truth."""
    from slicecli.datasets import load_depth
    from slicecli.localize.conf import rotation_for
    from slicecli.learned.data import read_image, rotated_tiles
    from slicecli.slicing import make_slices, reference_rotation_deg, roll_panorama, scene_positions

    sc = conf.slicing()
    rconf = SimpleNamespace(rotation_noise=conf.rotation_noise, seed=conf.val_seed)
    out = []
    for rec in records:
        if net.ground == "panorama":  # the single-shot net: truth is the camera
            from slicecli.learned.data import panorama_inputs

            rot = rotation_for(rec.query_id, rconf)
            pano, heading = roll_panorama(read_image(rec.pano_path, "panorama"), rot)
            ground, tiles, angles = panorama_inputs(pano, read_image(rec.tile_path, "tile"), rec.heading, net)
            out.append({"slices": ground, "tiles": tiles, "angles": angles, "truth": np.array([[rec.cam_x, rec.cam_y]]),
                        "heading": (heading + rec.heading) % 360.0, "S": rec.tile_size, "mpp": rec.meters_per_pixel})
            continue
        if not rec.depth_path:
            continue  # the metric is the scene-position error: no depth, no truth
        rot = rotation_for(rec.query_id, rconf)
        pano, heading = roll_panorama(read_image(rec.pano_path, "panorama"), rot)
        heading = (heading + rec.heading) % 360.0
        depth, _ = roll_panorama(load_depth(rec.depth_path, rec.depth_unit_m, pano.shape), rot)
        truth, _ = scene_positions(depth, sc, (rec.cam_x, rec.cam_y), rec.meters_per_pixel, heading, rec.tile_size)
        angles = np.array([reference_rotation_deg(i, sc.n, rec.heading) for i in range(sc.n)])
        tiles = rotated_tiles(read_image(rec.tile_path, "tile"), angles, net.tile_size)
        out.append({"slices": make_slices(pano, replace(sc, size=net.slice_size)), "tiles": tiles, "angles": angles,
                    "truth": truth, "heading": heading, "S": rec.tile_size, "mpp": rec.meters_per_pixel})
    return out


def evaluate(model, vset, net, device="cpu") -> dict:
    """Median slice scene-position error (m), share < 3 m, median heading error (deg); for a
    whole-panorama net the same keys hold the camera position error."""
    from slicecli.learned.estimator import predict_slices, restore

    if not vset:
        return {}
    model.eval()
    errs, oris = [], []
    for v in vset:
        xy, az, _ = predict_slices(model, v["slices"], v["tiles"], device)
        n = len(v["angles"])
        pts, hd = restore(xy, az, v["angles"], n, v["S"], net)
        errs.append(np.hypot(*(pts - v["truth"]).T) * v["mpp"])
        d = np.abs(hd - v["heading"]) % 360.0
        oris.append(np.minimum(d, 360.0 - d))
    e, o = np.concatenate(errs), np.concatenate(oris)
    return {"slices": int(e.size), "median_err_m": float(np.median(e)), "share_lt3m": float(np.mean(e < 3.0)),
            "mean_err_m": float(np.mean(e)), "median_ori_deg": float(np.median(o))}


# --------------------------------------------------------------------------------------------
def main(root, cities, split, val_split, out, *, config: str = "tiny", sets: dict | None = None,
         resume: bool = False, threads: int | None = None, device: str = "cpu", progress: bool = True,
         console=None) -> dict:
    """Train; returns the last epoch's metrics. ``sets``: ``--set`` overrides of the model
    config and the TrainConf (``supervision``, ``epochs``, ``seed`` are TrainConf fields);
    ``device``: cpu (deterministic), cuda..., or auto (CUDA when available)."""
    import torch

    from slicecli.learned.checkpoint import read_checkpoint
    from slicecli.learned.data import pano_samples, panorama_sample, training_records
    from slicecli.learned.model import SliceNet, SliceNetConf, make_conf, n_parameters

    out = Path(out)
    m_over, t_over = split_overrides(dict(sets or {}))
    start_epoch, ckpt = 0, None
    if resume and out.exists():
        ckpt = read_checkpoint(out)
        c = ckpt.get("config") or {}
        if not (isinstance(c.get("model"), dict) and isinstance(c.get("train"), dict)):
            raise SlicecliError("--resume needs a checkpoint written by `slicecli train slice`", path=out)
        net = SliceNetConf.from_dict(c["model"])
        tconf = TrainConf(**{**c["train"], **{k: v for k, v in t_over.items() if k == "epochs"}})
        start_epoch = int(ckpt.get("epoch", -1)) + 1
    else:
        net = make_conf(config, m_over)
        tconf = TrainConf(**t_over)
    if net.ground == "panorama" and tconf.supervision != "camera":
        raise SlicecliError("a whole-panorama network (ground = panorama) predicts the camera: "
                            "train it with --supervision camera")
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    set_deterministic(tconf.seed, threads, device)
    cities = list(cities)
    records, vrecords = training_records(root, cities, split, val_split, tconf.limit, tconf.val_limit)
    model = SliceNet(net).to(device)
    optimizer = make_optimizer(model, tconf)
    history = []
    if ckpt is not None:
        from slicecli.learned.checkpoint import check_state_dict, extract_state_dict

        sd = extract_state_dict(ckpt, out)
        check_state_dict(model, sd, out)
        model.load_state_dict(sd)
        if ckpt.get("optimizer"):
            optimizer.load_state_dict(ckpt["optimizer"])
        else:  # a stripped checkpoint (strip_checkpoint): weights only
            (console or training_progress(False, None)[1]).print(f"{out}: no optimizer state, resuming with a fresh optimizer")
        history = list((ckpt.get("metrics") or {}).get("history", []))
    sc = tconf.slicing()
    vset = validation_set(vrecords, tconf, net) if vrecords else []
    config_d = {"model": net.to_dict(), "train": asdict(tconf),
                "data": {"root": str(root), "cities": cities, "split": split, "val_split": val_split,
                         "panoramas": len(records), "val_panoramas": len(vset)}}
    bar, con = training_progress(progress, console)
    steps = math.ceil(len(records) / tconf.batch_panos)
    metrics = (ckpt or {}).get("metrics") or {}
    if start_epoch >= tconf.epochs:
        return metrics
    try:
        if bar:
            bar.start()
            task = bar.add_task("train", total=(tconf.epochs - start_epoch) * steps, info="")
        for epoch in range(start_epoch, tconf.epochs):
            t0 = time.perf_counter()
            for gr in optimizer.param_groups:
                gr["lr"] = lr_at(tconf, epoch)
            rng = np.random.default_rng([int(tconf.seed), epoch])
            order = rng.permutation(len(records))
            rots = rng.uniform(-tconf.rotation_noise, tconf.rotation_noise, len(records)) if tconf.rotation_noise > 0 \
                else np.zeros(len(records))
            sums, count = {}, 0
            for s in range(steps):
                idx = order[s * tconf.batch_panos:(s + 1) * tconf.batch_panos]
                rngs = [np.random.default_rng([int(tconf.seed), epoch, int(i)]) for i in idx]
                if net.ground == "panorama":
                    samples = [panorama_sample(records[i], net, rotation=float(rots[i]), shift_frac=tconf.shift_frac,
                                               rng=r) for i, r in zip(idx, rngs)]
                else:
                    samples = [pano_samples(records[i], sc, net, rotation=float(rots[i]), supervision=tconf.supervision,
                                            shift_frac=tconf.shift_frac, rng=r, scene_size=tconf.scene_size)
                               for i, r in zip(idx, rngs)]
                terms = train_step(model, optimizer, batch_tensors(samples), tconf)
                for k, v in terms.items():
                    sums[k] = sums.get(k, 0.0) + v
                count += 1
                if bar:
                    bar.update(task, advance=1, info=f"epoch {epoch + 1}/{tconf.epochs} loss {terms['loss']:.3f}")
            train_m = {k: v / max(count, 1) for k, v in sums.items()}
            val_m = evaluate(model, vset, net, device)
            metrics = {"epoch": epoch, "train": train_m, "val": val_m, "seconds": time.perf_counter() - t0,
                       "parameters": n_parameters(model), "ground": net.ground}
            line = f"epoch {epoch + 1}/{tconf.epochs}: loss {train_m.get('loss', float('nan')):.4f}"
            if val_m:
                what = "camera" if net.ground == "panorama" else "slice"
                line += (f"; val median {what} error {val_m['median_err_m']:.2f} m, < 3 m {100 * val_m['share_lt3m']:.1f} %, "
                         f"median heading error {val_m['median_ori_deg']:.1f} deg")
            metrics = end_epoch(out, model, optimizer, config_d, metrics, history, line, bar.console if bar else con)
    finally:
        if bar:
            bar.stop()
    return metrics


def end_epoch(out, model, optimizer, config_d, metrics, history, line, printer):
    """What both trainers do after an epoch: append ``metrics`` to ``history``, write the
    checkpoint atomically, print ``line`` (+ time and path) on ``printer`` (the bar's console,
    so it appears above the bar). Returns the metrics with the history, as stored."""
    from slicecli.learned.checkpoint import save_checkpoint

    history.append(metrics)
    metrics = {**metrics, "history": history}
    save_checkpoint(out, model, config=config_d, epoch=metrics["epoch"], optimizer=optimizer, metrics=metrics)
    printer.print(f"{line} ({metrics['seconds']:.0f} s) -> {out}")
    return metrics


def training_progress(progress, console):
    """``(bar or None, console)``: the trainers' progress bar on stderr (None when off)."""
    from rich.console import Console

    con = console or Console(stderr=True, highlight=False, soft_wrap=True)
    if not progress:
        return None, con
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    return Progress(TextColumn("training"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=con, transient=False), con
