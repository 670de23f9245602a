"""Stage: train the published Slice-Loc architecture (``slicecli train slice --config slice-loc``).

The public recipe (train_CCVPE_Model.py, losses.py, SkyMapDataset in datasets.py) on this
project's trainer (seeded epochs, progress, per-epoch validation, atomic checkpoints, resume):

* samples: every slice of every training panorama (``n`` per panorama); the panorama rolled by
  a seeded orientation noise ``r ~ U(+-rotation_noise)`` (the public preprocessing's ``o_rand *
  range``), slices of the ``slice-loc`` preset, each slice's tile prepared as at inference
  (:func:`slicecli.learned.sliceloc_pipeline.prepare_tile`) after a seeded shift
  ``U(+-shift_px)^2`` (px at the 640-px crop scale; public: 160);
* location target: the slice's scene point from depth (``supervision = scene``, the paper's) or
  the camera (``camera``), shifted and turned with the tile; the public Gaussian of ``sigma_px``
  (4) on its 512 x 512 grid (``linspace(-256 + o, 256 + o, 512)``, ``o = int(-d * 512 / crop)``);
* orientation target: ``90 + r`` deg, as (cos, sin) and split linearly between the two nearest
  of 16 bins (bin ``16 - floor(a / 22.5)`` and its neighbour, the public layout);
* loss = CE(heatmap logits, normalised Gaussian) + ``w_nce`` (1e4) * mean over the six levels of
  InfoNCE(scores / ``nce_temperature`` (0.1), the binned Gaussian max-pooled to the level; cells
  above 1e-2 are positives weighted by their value) + ``w_ori`` (10) * the Gaussian-weighted
  squared error of the (cos, sin) field, each per batch as the public losses;
* Adam (betas 0.9, 0.999), ``lr`` 1e-4 halved after every epoch (``lr_decay``), 6 epochs.

A slice whose target leaves the 512 frame is left out of its batch (the public code would skip
the whole step on the NaN it makes). Validation: the estimator's own inference path
(:class:`~slicecli.learned.sliceloc_pipeline.SliceLocEstimator`) on each held-out panorama with
``localize --seed val_seed``'s orientation noise; metrics as ``train slice`` reports them.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.learned.runtime import resolve_device

N_BINS = 16


@dataclass
class SliceLocTrainConf:
    """Training settings of the published architecture (units: deg, px, m)."""

    supervision: str = "scene"  # scene | camera
    epochs: int = 6
    batch_panos: int = 1  # panoramas per step; a step sees their n slices each (public: 12 slices)
    lr: float = 1e-4
    lr_decay: float = 0.5  # the learning rate is multiplied by this after every epoch
    w_nce: float = 1e4
    w_ori: float = 10.0
    nce_temperature: float = 0.1
    sigma_px: float = 4.0
    rotation_noise: float = 45.0
    shift_px: float = 160.0  # +- px at the 640-px crop scale (scaled with the crop)
    slices: int = 12
    scene_window_m: float | None = 20.0
    scene_size: int = 256  # slice side (px) at which the scene targets are averaged
    seed: int = 0
    val_seed: int = 0
    limit: int | None = None
    val_limit: int | None = None

    def __post_init__(self):
        if self.supervision not in ("scene", "camera"):
            raise SlicecliError(f"train: supervision must be scene or camera, got {self.supervision!r}")
        if self.epochs < 1 or self.batch_panos < 1:
            raise SlicecliError("train: epochs and batch_panos must be >= 1")
        if self.slices < 4 or self.slices % 2:
            raise SlicecliError(f"train: slice-loc needs an even number of slices >= 4, got {self.slices}")

    @classmethod
    def from_dict(cls, d):
        from slicecli.config import check_keys

        return cls(**check_keys(cls, d, "slice-loc train"))


# --------------------------------------------------------------------------------------------
# targets (numpy) and losses (torch)
def public_rotate(xy, centre: float, angle_deg: float):
    """The public ``rotate_point``: ``[[cos t, sin t], [-sin t, cos t]] (p - c) + c`` (a
    counter-clockwise turn on screen by ``angle``, as PIL rotates the tile)."""
    t = math.radians(angle_deg)
    d = np.asarray(xy, dtype=np.float64) - centre
    return np.stack([math.cos(t) * d[..., 0] + math.sin(t) * d[..., 1],
                     -math.sin(t) * d[..., 0] + math.cos(t) * d[..., 1]], axis=-1) + centre


def location_target(d, crop: float, sigma: float = 4.0, size: int = 512):
    """The public Gaussian location target of an offset ``d = (dx, dy)`` from the turned tile's
    centre (raw px): (size, size) float32, peak 1 at about ``size/2 + d size / crop``."""
    ox = int(-d[0] * size / crop)
    oy = int(-d[1] * size / crop)
    x, y = np.meshgrid(np.linspace(-size / 2 + ox, size / 2 + ox, size), np.linspace(-size / 2 + oy, size / 2 + oy, size))
    return np.exp(-(x * x + y * y) / (2.0 * sigma ** 2)).astype(np.float32)


def orientation_bins(angle: float) -> np.ndarray:
    """(16,) weights of the public binning of an orientation ``angle`` (deg in [0, 360])."""
    w = np.zeros(N_BINS)
    index, ratio = int(angle // 22.5), (angle % 22.5) / 22.5
    if index == 0:
        w[0], w[15] = 1.0 - ratio, ratio
    else:
        w[(16 - index) % N_BINS], w[(16 - index - 1) % N_BINS] = 1.0 - ratio, ratio
    return w


def wrap_orientation(a: float) -> float:
    """The public wrap of ``90 + r`` into [0, 360]."""
    return a + 360.0 if a < 0 else (a - 360.0 if a > 360 else a)


def info_nce(scores, labels, temperature: float = 0.1):
    """The public InfoNCE: scores, labels (B, K) -> scalar; positives are labels > 1e-2,
    weighted by their label, over the whole batch."""
    import torch

    logp = torch.log_softmax(scores / temperature, dim=1)
    mask = labels > 1e-2
    w = labels[mask]
    return -(logp[mask] * w).sum() / w.sum()


def losses(out, gauss, bins, ori_t, conf: SliceLocTrainConf):
    """Loss terms of one batch. out: the net's outputs; gauss (B, 1, 512, 512) raw Gaussian
    targets; bins (B, 16) orientation-bin weights; ori_t (B, 2) target (cos, sin).
    Returns ``(total, {name: float})``."""
    import torch
    import torch.nn.functional as F

    logits, _, ori = out[:3]
    B = logits.shape[0]
    g = gauss.flatten(1)
    ce = -(g / g.sum(dim=1, keepdim=True) * torch.log_softmax(logits, dim=1)).sum() / B
    nce = []
    for s in out[3:]:
        k = gauss.shape[-1] // s.shape[-1]
        pooled = F.max_pool2d(gauss, k, stride=k)  # max-pool of (w x g) = w x max-pool of g, w >= 0
        lab = bins[:, :, None, None] * pooled
        nce.append(info_nce(s.flatten(1), lab.flatten(1), conf.nce_temperature))
    l_nce = torch.stack(nce).mean()
    l_ori = (((ori_t[:, :, None, None] - ori) ** 2).sum(dim=1, keepdim=True) * gauss).sum() / B
    total = ce + conf.w_nce * l_nce + conf.w_ori * l_ori
    return total, {"ce": float(ce.detach()), "nce": float(l_nce.detach()), "ori": float(l_ori.detach())}


# --------------------------------------------------------------------------------------------
def pano_samples(rec, conf: SliceLocTrainConf, *, rotation: float, rng):
    """The ``n`` samples of one panorama (dict of numpy arrays, only the slices whose target
    lies in the 512 frame): ``slices, tiles (k, 512, 512, 3)`` uint8 RGB, ``gauss (k, 512, 512)``,
    ``bins (k, 16)``, ``ori (k, 2)``."""
    from slicecli.datasets import load_depth
    from slicecli.learned.data import read_image
    from slicecli.learned.sliceloc_pipeline import PUBLIC_CROP, SLICING, prepare_tile, tile_rotation
    from slicecli.slicing import make_slices, roll_panorama, scene_positions

    n, S = conf.slices, rec.tile_size
    crop = S if S < PUBLIC_CROP else PUBLIC_CROP
    pano, roll = roll_panorama(read_image(rec.pano_path, "panorama"), rotation)
    heading = (roll + rec.heading) % 360.0
    sc = replace(SLICING, n=n)
    if conf.supervision == "scene":
        if not rec.depth_path:
            raise SlicecliError("scene supervision needs a depth map for every training panorama "
                                "(or --supervision camera)", path=rec.pano_path)
        depth, _ = roll_panorama(load_depth(rec.depth_path, rec.depth_unit_m, pano.shape), rotation)
        truth, _ = scene_positions(depth, replace(sc, size=conf.scene_size, window_m=conf.scene_window_m),
                                   (rec.cam_x, rec.cam_y), rec.meters_per_pixel, heading, S)
    else:
        truth = np.tile([[rec.cam_x, rec.cam_y]], (n, 1))
    tile = read_image(rec.tile_path, "tile")
    slices = make_slices(pano, sc)[..., ::-1]
    shifts = rng.uniform(-conf.shift_px, conf.shift_px, (n, 2)) * crop / PUBLIC_CROP
    o = wrap_orientation(90.0 + ((roll + 180.0) % 360.0 - 180.0))
    keep, tiles, gauss = [], [], []
    for i in range(n):
        p = public_rotate(truth[i] + shifts[i], S / 2.0, tile_rotation(i, n, rec.heading))
        d = p - S / 2.0
        if np.any(np.abs(d * 512.0 / crop) > 255.0):
            continue  # the target left the network's frame
        keep.append(i)
        tiles.append(prepare_tile(tile, i, n, rec.heading, shifts[i], crop))
        gauss.append(location_target(d, crop, conf.sigma_px))
    k = len(keep)
    return {"slices": np.ascontiguousarray(slices[keep]), "tiles": np.stack(tiles) if k else np.zeros((0, 512, 512, 3), np.uint8),
            "gauss": np.stack(gauss) if k else np.zeros((0, 512, 512), np.float32),
            "bins": np.tile(orientation_bins(o), (k, 1)), "ori": np.tile([math.cos(math.radians(o)), math.sin(math.radians(o))], (k, 1))}


def validation_pairs(records, conf: SliceLocTrainConf):
    """Held-out panoramas as the estimator sees them, with their per-slice scene truth (our order)."""
    from slicecli.datasets import load_depth
    from slicecli.localize.conf import rotation_for
    from slicecli.estimators import PairInput
    from slicecli.learned.data import read_image
    from slicecli.slicing import SliceConf, roll_panorama, scene_positions

    sc = SliceConf(n=conf.slices, window_m=conf.scene_window_m)
    rconf = SimpleNamespace(rotation_noise=conf.rotation_noise, seed=conf.val_seed)
    out = []
    for rec in records:
        if not rec.depth_path:
            continue
        rot = rotation_for(rec.query_id, rconf)
        pano, roll = roll_panorama(read_image(rec.pano_path, "panorama"), rot)
        heading = (roll + rec.heading) % 360.0
        depth, _ = roll_panorama(load_depth(rec.depth_path, rec.depth_unit_m, pano.shape), rot)
        truth, _ = scene_positions(depth, sc, (rec.cam_x, rec.cam_y), rec.meters_per_pixel, heading, rec.tile_size)
        item = PairInput(rec.query_id, "", pano, read_image(rec.tile_path, "tile"), rec.meters_per_pixel, 2.5,
                         rec.heading, conf.rotation_noise, sc)
        out.append((item, truth, heading))
    return out


def evaluate(net, vpairs, device="cpu") -> dict:
    """Median slice scene-position error (m), share < 3 m, median heading error (deg)."""
    from slicecli.learned.sliceloc_pipeline import SliceLocEstimator

    if not vpairs:
        return {}
    net.eval()
    est = SliceLocEstimator.from_net(net, device)
    errs, oris = [], []
    for item, truth, heading in vpairs:
        poses, _ = est.run(item)
        errs.append(np.hypot(*(poses.xy - truth).T) * item.meters_per_pixel)
        d = np.abs(poses.heading - heading) % 360.0
        oris.append(np.minimum(d, 360.0 - d))
    e, o = np.concatenate(errs), np.concatenate(oris)
    return {"slices": int(e.size), "median_err_m": float(np.median(e)), "share_lt3m": float(np.mean(e < 3.0)),
            "mean_err_m": float(np.mean(e)), "median_ori_deg": float(np.median(o))}


def _batch(samples, device, dtype):
    import torch

    from slicecli.learned.runtime import imagenet_tensor

    cat = {k: np.concatenate([s[k] for s in samples]) for k in samples[0]}
    return (imagenet_tensor(cat["slices"], dtype).to(device), imagenet_tensor(cat["tiles"], dtype).to(device),
            torch.from_numpy(cat["gauss"][:, None]).to(device, dtype), torch.from_numpy(cat["bins"]).to(device, dtype),
            torch.from_numpy(cat["ori"]).to(device, dtype))


def main(root, cities, split, val_split, out, *, sets: dict | None = None, init=None, resume: bool = False,
         threads: int | None = None, device: str = "cpu", progress: bool = True, console=None) -> dict:
    """Train; returns the last epoch's metrics (the same keys as ``train slice`` for SliceNet).
    ``init``: a Slice-Loc checkpoint (released or ours) to start from, loaded strictly."""
    import torch

    from slicecli.learned.checkpoint import check_state_dict, extract_state_dict, read_checkpoint
    from slicecli.learned.data import training_records
    from slicecli.learned.model import n_parameters
    from slicecli.learned.sliceloc import SliceLocNet, state_dict_of
    from slicecli.learned.train import end_epoch, set_deterministic, training_progress

    out = Path(out)
    sets = dict(sets or {})
    known = {f.name for f in fields(SliceLocTrainConf)}
    unknown = sorted(set(sets) - known)
    if unknown:
        raise SlicecliError(f"unknown slice-loc train setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    start_epoch, ckpt = 0, None
    if resume and out.exists():
        ckpt = read_checkpoint(out)
        c = ckpt.get("config") or {}
        if (c.get("model") or {}).get("name") != "slice-loc" or not isinstance(c.get("train"), dict):
            raise SlicecliError("--resume needs a checkpoint written by `slicecli train slice --config slice-loc`", path=out)
        conf = SliceLocTrainConf.from_dict({**c["train"], **({"epochs": sets["epochs"]} if "epochs" in sets else {})})
        start_epoch = int(ckpt.get("epoch", -1)) + 1
    else:
        conf = SliceLocTrainConf.from_dict(sets)
    device = resolve_device(device)
    set_deterministic(conf.seed, threads, device)
    cities = list(cities)
    records, vrecords = training_records(root, cities, split, val_split, conf.limit, conf.val_limit)
    model = SliceLocNet()
    src = out if ckpt is not None else init
    if src is not None:
        sd = extract_state_dict(ckpt, out) if ckpt is not None else state_dict_of(init)
        check_state_dict(model, sd, src, what="published Slice-Loc model (CVM_Slice_Loc)")
        model.load_state_dict(sd)
    model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=conf.lr, betas=(0.9, 0.999))
    history = []
    if ckpt is not None:
        if ckpt.get("optimizer"):
            optimizer.load_state_dict(ckpt["optimizer"])
        history = list((ckpt.get("metrics") or {}).get("history", []))
    vpairs = validation_pairs(vrecords, conf) if vrecords else []
    config_d = {"model": {"name": "slice-loc", "architecture": "CVM_Slice_Loc"}, "train": asdict(conf),
                "data": {"root": str(root), "cities": list(cities), "split": split, "val_split": val_split,
                         "panoramas": len(records), "val_panoramas": len(vpairs),
                         "init": None if init is None else str(init)}}
    bar, con = training_progress(progress, console)
    steps = math.ceil(len(records) / conf.batch_panos)
    metrics = (ckpt or {}).get("metrics") or {}
    if start_epoch >= conf.epochs:
        return metrics
    dtype = next(model.parameters()).dtype
    try:
        if bar:
            bar.start()
            task = bar.add_task("train", total=(conf.epochs - start_epoch) * steps, info="")
        for epoch in range(start_epoch, conf.epochs):
            t0 = time.perf_counter()
            for gr in optimizer.param_groups:
                gr["lr"] = conf.lr * conf.lr_decay ** epoch
            rng = np.random.default_rng([int(conf.seed), epoch])
            order = rng.permutation(len(records))
            rots = rng.uniform(-conf.rotation_noise, conf.rotation_noise, len(records)) if conf.rotation_noise > 0 \
                else np.zeros(len(records))
            sums, count = {}, 0
            for s in range(steps):
                idx = order[s * conf.batch_panos:(s + 1) * conf.batch_panos]
                samples = [pano_samples(records[i], conf, rotation=float(rots[i]),
                                        rng=np.random.default_rng([int(conf.seed), epoch, int(i)])) for i in idx]
                samples = [x for x in samples if len(x["tiles"])]
                if samples:
                    grd, sat, gauss, bins, ori = _batch(samples, device, dtype)
                    model.train()
                    optimizer.zero_grad(set_to_none=True)
                    loss, terms = losses(model(grd, sat), gauss, bins, ori, conf)
                    loss.backward()
                    optimizer.step()
                    terms["loss"] = float(loss.detach())
                    for k, v in terms.items():
                        sums[k] = sums.get(k, 0.0) + v
                    count += 1
                if bar:
                    info = f"epoch {epoch + 1}/{conf.epochs}" + (f" loss {sums['loss'] / count:.3f}" if count else "")
                    bar.update(task, advance=1, info=info)
            train_m = {k: v / max(count, 1) for k, v in sums.items()}
            val_m = evaluate(model, vpairs, device)
            metrics = {"epoch": epoch, "train": train_m, "val": val_m, "seconds": time.perf_counter() - t0,
                       "parameters": n_parameters(model), "ground": "slice", "steps": count}
            line = f"epoch {epoch + 1}/{conf.epochs}: loss {train_m.get('loss', float('nan')):.4f}"
            if val_m:
                line += (f"; val median slice error {val_m['median_err_m']:.2f} m, < 3 m {100 * val_m['share_lt3m']:.1f} %, "
                         f"median heading error {val_m['median_ori_deg']:.1f} deg")
            metrics = end_epoch(out, model, optimizer, config_d, metrics, history, line, bar.console if bar else con)
    finally:
        if bar:
            bar.stop()
    return metrics
