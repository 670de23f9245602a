"""Stage: train the published Slice-Loc architecture (``slicecli train slice --config slice-loc``).

The public recipe (train_CCVPE_Model.py, losses.py, SkyMapDataset in datasets.py) on this
project's one training loop (:mod:`slicecli.learned.trainer`: seeded epochs, progress, per-epoch
validation, atomic checkpoints, resume):

* samples: every slice of every training panorama (``n`` per panorama); the panorama rolled by
  a seeded orientation noise ``r ~ U(+-rotation_noise)`` (the public preprocessing's ``o_rand *
  range``), slices of the ``slice-loc`` preset, each slice's tile prepared as at inference
  (:func:`slicecli.learned.sliceloc.data.prepare_tile`) after a seeded shift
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
(:class:`~slicecli.learned.sliceloc.estimator.SliceLocEstimator`) on each held-out panorama with
``localize --seed val_seed``'s orientation noise; metrics as ``train slice`` reports them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.learned.distributed import global_sum, world_size
from slicecli.learned.runtime import resolve_device
from slicecli.learned.sliceloc.data import sliceloc_samples
from slicecli.learned.sliceloc.model import WHAT
from slicecli.learned.trainer import (PanoramaFamily, check_panorama_schedule, n_parameters, slice_line, slice_metrics,
                                      train)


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
        check_panorama_schedule(self)
        if self.slices < 4 or self.slices % 2:
            raise SlicecliError(f"train: slice-loc needs an even number of slices >= 4, got {self.slices}")

    @classmethod
    def from_dict(cls, d):
        from slicecli.config import check_keys

        return cls(**check_keys(cls, d, "slice-loc train"))


# --------------------------------------------------------------------------------------------
# targets (numpy) and losses (torch)
SCORE_LEVELS = 6  # the published network's matching levels (its outputs after the first three)


def info_nce(scores, labels, temperature: float = 0.1, den=None):
    """The public InfoNCE: scores, labels (B, K) -> scalar; positives are labels > 1e-2,
    weighted by their label, over the whole batch. ``den``: the weights' sum to divide by
    (default this batch's; in a process group the step's over all ranks)."""
    import torch

    logp = torch.log_softmax(scores / temperature, dim=1)
    mask = labels > 1e-2
    w = labels[mask]
    return -(logp[mask] * w).sum() / (w.sum() if den is None else den)


def level_labels(out, gauss, bins):
    """The InfoNCE labels (B, K) of each matching level: the orientation-bin weights times the
    Gaussian max-pooled to the level."""
    import torch.nn.functional as F

    labels = []
    for s in out[3:]:
        k = gauss.shape[-1] // s.shape[-1]
        pooled = F.max_pool2d(gauss, k, stride=k)  # max-pool of (w x g) = w x max-pool of g, w >= 0
        labels.append((bins[:, :, None, None] * pooled).flatten(1))
    return labels


def loss_normalisers(out, labels):
    """``[slices, the positive label weights' sum of each level]``: the denominators of the losses
    (one tensor, so a process group sums them in one all-reduce)."""
    import torch

    B = out[0].shape[0]
    return torch.stack([torch.tensor(float(B), dtype=labels[0].dtype, device=labels[0].device),
                        *(lab[lab > 1e-2].sum() for lab in labels)])


def losses(out, gauss, bins, ori_t, conf: SliceLocTrainConf, den=None):
    """Loss terms of one batch. out: the net's outputs; gauss (B, 1, 512, 512) raw Gaussian
    targets; bins (B, 16) orientation-bin weights; ori_t (B, 2) target (cos, sin).
    Returns ``(total, {name: float})``. ``den``: :func:`loss_normalisers` to divide by (default
    this batch's; in a process group summed over the ranks, so total and terms are this rank's
    shares of the step's)."""
    import torch

    logits, _, ori = out[:3]
    labels = level_labels(out, gauss, bins)
    den = loss_normalisers(out, labels) if den is None else den
    g = gauss.flatten(1)
    ce = -(g / g.sum(dim=1, keepdim=True) * torch.log_softmax(logits, dim=1)).sum() / den[0]
    nce = [info_nce(s.flatten(1), lab, conf.nce_temperature, den[1 + j])
           for j, (s, lab) in enumerate(zip(out[3:], labels, strict=True))]
    l_nce = torch.stack(nce).mean()
    l_ori = (((ori_t[:, :, None, None] - ori) ** 2).sum(dim=1, keepdim=True) * gauss).sum() / den[0]
    total = ce + conf.w_nce * l_nce + conf.w_ori * l_ori
    return total, {"ce": float(ce.detach()), "nce": float(l_nce.detach()), "ori": float(l_ori.detach())}


# --------------------------------------------------------------------------------------------
def validation_pairs(records, conf: SliceLocTrainConf):
    """Held-out panoramas as the estimator sees them, with their per-slice scene truth (our order)."""
    from slicecli.datasets import load_depth
    from slicecli.estimators import PairInput
    from slicecli.images import read_image
    from slicecli.localize.conf import rotation_for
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
    from slicecli.learned.sliceloc.estimator import SliceLocEstimator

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
    return slice_metrics(errs, oris)


def _batch(samples, device, dtype):
    import torch

    from slicecli.learned.runtime import imagenet_tensor

    cat = {k: np.concatenate([s[k] for s in samples]) for k in samples[0]}
    return (imagenet_tensor(cat["slices"], dtype).to(device), imagenet_tensor(cat["tiles"], dtype).to(device),
            torch.from_numpy(cat["gauss"][:, None]).to(device, dtype), torch.from_numpy(cat["bins"]).to(device, dtype),
            torch.from_numpy(cat["ori"]).to(device, dtype))


class SliceLocFamily(PanoramaFamily):
    """The Slice-Loc family on :func:`slicecli.learned.trainer.train`: Adam, the learning rate
    times ``lr_decay`` per epoch; a step sees the in-frame slices of ``batch_panos`` panoramas
    (none: no step). ``init``: a Slice-Loc checkpoint to start from (loaded strictly unless
    ``load_init`` is false: a resumed run, whose weights come from its own checkpoint)."""

    what = WHAT
    bar_mean = True

    def __init__(self, conf: SliceLocTrainConf, init=None, load_init: bool = True):
        self.conf, self.init, self.load_init = conf, init, load_init

    def model_config(self):
        return {"name": "slice-loc", "architecture": "CVM_Slice_Loc"}

    def data_config(self):
        return {"init": None if self.init is None else str(self.init)}

    def build_model(self, device):
        from slicecli.learned.checkpoint import load_state_dict_strict, read_state_dict
        from slicecli.learned.sliceloc.model import SliceLocNet

        model = SliceLocNet()
        if self.init is not None and self.load_init:
            load_state_dict_strict(model, read_state_dict(self.init), self.init, WHAT)
        return model.to(device)

    def make_optimizer(self, model):
        import torch

        return torch.optim.Adam(model.parameters(), lr=self.conf.lr, betas=(0.9, 0.999))

    def lr_at(self, epoch):
        return self.conf.lr * self.conf.lr_decay ** epoch

    def validation_set(self, records):
        return validation_pairs(records, self.conf)

    def prepare(self, records, step):
        """The step's in-frame slice samples (numpy; panoramas without one left out)."""
        samples = [sliceloc_samples(records[i], self.conf, rotation=rot, rng=r) for i, rot, r in step]
        return [x for x in samples if len(x["tiles"])]

    def step(self, model, optimizer, records, step, device):
        import torch

        samples, stepper = step, self.stepper
        dtype = next(model.parameters()).dtype
        if not samples:
            if world_size() == 1:
                return None
            # a rank without slices in a step others have: it joins the step's collectives
            model.train()
            optimizer.zero_grad(set_to_none=True)
            den = global_sum(torch.zeros(1 + SCORE_LEVELS, dtype=dtype, device=device))
            if float(den[0]) > 0:
                stepper.update(model, optimizer, None)
            return None
        grd, sat, gauss, bins, ori = _batch(samples, device, dtype)
        model.train()
        optimizer.zero_grad(set_to_none=True)
        with stepper.autocast():
            out = model(grd, sat)
            den = global_sum(loss_normalisers(out, level_labels(out, gauss, bins)))
            loss, terms = losses(out, gauss, bins, ori, self.conf, den)
        stepper.update(model, optimizer, loss)
        terms["loss"] = float(loss.detach())
        return terms

    def evaluate(self, model, vset, device, epoch):
        return evaluate(model, vset, device)

    def epoch_metrics(self, model, epoch, train_m, val_m, seconds, steps):
        metrics = {"epoch": epoch, "train": train_m, "val": val_m, "seconds": seconds,
                   "parameters": n_parameters(model), "ground": "slice", "steps": steps}
        return metrics, slice_line(epoch, self.conf.epochs, train_m, val_m)


def main(root, cities, split, val_split, out, *, config: str = "slice-loc", sets: dict | None = None, init=None,
         resume: bool = False, threads: int | None = None, device: str = "cpu", progress: bool = True,
         console=None, amp: str | None = None, workers: int = 0) -> dict:
    """Train; returns the last epoch's metrics (the same keys as the CCVPE family's).
    ``init``: a Slice-Loc checkpoint (released or ours) to start from, loaded strictly;
    ``config``: the CLI's ``--config`` (``slice-loc``, the family's one architecture)."""
    from slicecli.config import check_keys
    from slicecli.learned.checkpoint import read_checkpoint

    out = Path(out)
    sets = check_keys(SliceLocTrainConf, sets, "slice-loc train")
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
    family = SliceLocFamily(conf, init, load_init=ckpt is None)
    return train(family, root, cities, split, val_split, out, ckpt=ckpt, start_epoch=start_epoch, threads=threads,
                 device=resolve_device(device), progress=progress, console=console, amp=amp, workers=workers)
