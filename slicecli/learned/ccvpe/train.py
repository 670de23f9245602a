"""Stage: train the CCVPE family's network (``slicecli train slice --config tiny|tiny-pano|paper``)
on the one training loop (:mod:`slicecli.learned.trainer`).

Data: every panorama of the training split(s) with its positive tile; per epoch ``e`` a seeded
RNG ``(seed, e)`` draws the panorama order, each panorama's orientation noise (a roll of
``U(+-rotation_noise)`` deg, as ``slicecli localize`` simulates it) and every slice's tile shift
(``+-shift_frac`` of the tile); the ``n`` slices come from :func:`slicecli.slicing.make_slices`
and each sees the tile rotated to the reference direction (frame: :mod:`slicecli.learned.ccvpe.data`).
Targets: the slice's **scene position** from depth (default, the paper's) or the **camera
position** (``supervision = camera``, the ablation), and its viewing azimuth.

Losses (weights are config), per sample, averaged over the batch:

* heatmap: cross-entropy of ``softmax(heatmap)`` against a Gaussian of ``sigma_px`` output px
  around the target, normalised over the grid;
* InfoNCE per matching level: the cosine similarity (/ ``nce_temperature``) at the target cell
  in the target's orientation bin against every other cell of that bin;
* orientation: ``1 - cos(pred - target)`` of the normalised (cos, sin) field around the
  target pixel (weights: a normalised Gaussian of ``ori_sigma_px``).

A sample whose target falls outside the tile contributes nothing; with the no-match bin
(config ``tiny-match``) it is trained towards that bin instead, and so are the hard negatives
(``neg_share`` of the slices see a tile of their city that does not contain the camera:
:mod:`slicecli.learned.ccvpe.negatives`): the heatmap term becomes the cross-entropy over the
``H W + 1`` bins (Gaussian target for a match, the extra bin for no match), InfoNCE and
orientation stay on the matches. ``init``: start from a ccvpe checkpoint (e.g. the shipped
``slice_tiny.pt``), the no-match head freshly initialised.

Validation (per epoch, on a held-out split): the estimator's own inference path on each
panorama with the orientation noise ``localize --seed val_seed`` would use; metrics are the
median slice scene-position error (m, against depth truth at full slice size, as localize
computes it), the share below 3 m, and the median camera-heading error (deg).

Deterministic on the CPU (on CUDA: seeded, not bitwise reproducible): seeded init (``torch.manual_seed``), deterministic algorithms, the
samples drawn from per-panorama RNGs only (``--workers`` DataLoader processes give the same
checkpoint). A checkpoint is written atomically after every epoch;
``resume`` continues from it (per-epoch RNGs make the result equal to an uninterrupted run).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.learned.distributed import global_sum
from slicecli.learned.negatives import NegativePoolConf
from slicecli.learned.runtime import resolve_device
from slicecli.learned.trainer import (PanoramaFamily, Stepper, check_panorama_schedule, n_parameters, resume_state,
                                      slice_line, slice_metrics, split_sets, train)


@dataclass
class CCVPETrainConf(NegativePoolConf):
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
    # hard negatives (tiny-match): share of slices shown a tile without the camera and the share
    # of negatives drawn from the retrieval's near misses (the pools: NegativePoolConf's neg_*)
    neg_share: float = 0.0
    neg_retrieval_share: float = 0.5
    # panoramas per epoch (None: all): epoch e takes the first ones of its seeded permutation,
    # a fresh random subset each epoch (checkpoints and the cosine schedule at this granularity)
    panos_per_epoch: int | None = None

    def __post_init__(self):
        check_panorama_schedule(self)
        if not 0 <= self.shift_frac < 0.5:
            raise SlicecliError(f"train: shift_frac must be in [0, 0.5), got {self.shift_frac}")
        if not (0 <= self.neg_share < 1 and 0 <= self.neg_retrieval_share <= 1):
            raise SlicecliError("train: neg_share must be in [0, 1) and neg_retrieval_share in [0, 1]")

    def slicing(self):
        from slicecli.slicing import SliceConf

        return SliceConf(n=self.slices, hfov=self.hfov, vfov=self.vfov, pitch=self.pitch, window_m=self.scene_window_m)


def split_overrides(sets: dict):
    """``--set`` pairs -> (model overrides, train overrides); unknown keys are errors."""
    from slicecli.learned.ccvpe.model import CCVPEConf

    return split_sets(sets, CCVPEConf, CCVPETrainConf)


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


NORMALISERS = 2  # compute_losses' stacked step normalisers (valid samples, all samples)


def compute_losses(out: dict, target, azimuth, conf: CCVPETrainConf, net, match=None):
    """Loss terms of one batch.

    out: CCVPENet outputs; target (B, 2) output px (float tensor); azimuth (B,) deg (rotated
    frame); match (B,) bool (the no-match target, :mod:`~slicecli.learned.ccvpe.negatives`;
    None: the target is on the grid). Returns ``(total, {name: float})``. Without the no-match
    bin, samples that do not match are left out (all out: a zero loss that still has a graph);
    with it, every sample counts in the heatmap term (a match: the Gaussian over the cells, no
    match: the extra bin) and the matches in the other terms. In a process group the batch is
    this rank's share of the step and the means are over the step's samples on all ranks
    (:func:`~slicecli.learned.distributed.global_sum`): total and terms are this rank's shares.
    """
    import torch
    import torch.nn.functional as F

    from slicecli.learned.ccvpe.model import joint_log_softmax

    hm = out["heatmap"]
    B, H, W = hm.shape
    valid = (target[:, 0] >= 0) & (target[:, 0] <= W - 1) & (target[:, 1] >= 0) & (target[:, 1] <= H - 1)
    if match is not None:
        valid = valid & match
    # the step's normalisers over all ranks in one collective: valid samples, all samples (an
    # empty rank joins it with zeros: train_step, NORMALISERS)
    den = global_sum(torch.stack([valid.float().sum(), torch.tensor(float(B), device=hm.device)]))
    w = valid.float() / den[0].clamp_min(1.0)
    g = gaussian_targets(target.clamp(0, W - 1), H, W, conf.sigma_px).reshape(B, -1)
    w_hm = w
    if "no_match" in out:
        logp = joint_log_softmax(out)
        l_hm = torch.where(valid, -(g * logp[:, :-1]).sum(dim=1), -logp[:, -1])
        w_hm = torch.ones(B, device=hm.device) / den[1]  # every sample counts: the mean over all ranks' samples
    else:
        logp = F.log_softmax(hm.reshape(B, -1), dim=1)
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
    total = (conf.w_heatmap * w_hm * l_hm + w * (conf.w_nce * l_nce + conf.w_ori * l_ori)).sum()
    terms = {k: float((ww * v).sum().detach()) for k, ww, v in (("heatmap", w_hm, l_hm), ("nce", w, l_nce), ("ori", w, l_ori))}
    if "no_match" in out:
        p_nm = logp[:, -1].detach().exp()
        terms["match_acc"] = float(((p_nm < 0.5) == valid).float().mean())
    return total, terms


def batch_tensors(samples):
    """Concatenate :func:`~slicecli.learned.ccvpe.data.slice_samples` dicts -> (slices, tiles,
    target, azimuth) tensors, and ``match`` when the samples carry it."""
    import torch

    from slicecli.learned.ccvpe.data import image_tensor

    slices = image_tensor(np.concatenate([s["slices"] for s in samples]))
    tiles = image_tensor(np.concatenate([s["tiles"] for s in samples]))
    target = torch.from_numpy(np.concatenate([s["target"] for s in samples])).float()
    az = torch.from_numpy(np.concatenate([s["azimuth"] for s in samples])).float()
    if all("match" in s for s in samples):
        return slices, tiles, target, az, torch.from_numpy(np.concatenate([s["match"] for s in samples]))
    return slices, tiles, target, az


def train_step(model, optimizer, batch, conf: CCVPETrainConf, stepper: Stepper | None = None):
    """One optimisation step on ``batch`` = (slices, tiles, target, azimuth[, match]); returns the terms.
    ``stepper``: autocast and update (:class:`~slicecli.learned.trainer.Stepper`; default plain
    fp32 backward and step). ``batch`` None: this rank has no panorama in the step (a short last
    step in a process group): it joins the step's collectives with nothing and returns None."""
    import torch

    stepper = stepper or Stepper()
    if batch is None:
        model.train()
        optimizer.zero_grad(set_to_none=True)
        dev = next(model.parameters()).device
        global_sum(torch.zeros(NORMALISERS, device=dev))  # compute_losses' one collective, with nothing
        stepper.update(model, optimizer, None)
        return None
    dev = next(model.parameters()).device
    slices, tiles, target, az, *match = (t.to(dev) for t in batch)
    model.train()
    optimizer.zero_grad(set_to_none=True)
    with stepper.autocast():
        out = model(slices, tiles)
        loss, terms = compute_losses(out, target, az, conf, model.conf, match[0] if match else None)
    stepper.update(model, optimizer, loss)
    terms["loss"] = float(loss.detach())
    return terms


def make_optimizer(model, conf: CCVPETrainConf):
    import torch

    return torch.optim.AdamW(model.parameters(), lr=conf.lr, weight_decay=conf.weight_decay)


def lr_at(conf: CCVPETrainConf, epoch: int) -> float:
    """Cosine decay from ``lr`` (epoch 0) towards 5 % of it (last epoch)."""
    f = 0.5 * (1.0 + math.cos(math.pi * epoch / max(conf.epochs, 1)))
    return conf.lr * (0.05 + 0.95 * f)


# --------------------------------------------------------------------------------------------
# validation
def validation_set(records, conf: CCVPETrainConf, net, pools=None):
    """Fixed inputs of the held-out panoramas: per panorama the estimator's inputs and truth;
    with ``pools`` (:func:`~slicecli.learned.negatives.negative_pools`, a no-match net)
    also one negative pair per panorama: its slices against a ring neighbour without the camera
    (drawn by RNG ``(val_seed, i)``), all slices seeing that one tile as in localization."""
    from slicecli.datasets import load_depth
    from slicecli.images import read_image
    from slicecli.learned.ccvpe.data import rotated_tiles
    from slicecli.localize.conf import rotation_for
    from slicecli.slicing import make_slices, reference_rotation_deg, roll_panorama, scene_positions

    sc = conf.slicing()
    rconf = SimpleNamespace(rotation_noise=conf.rotation_noise, seed=conf.val_seed)
    out = []
    for rec in records:
        if net.ground == "panorama":  # the single-shot net: truth is the camera
            from slicecli.learned.ccvpe.data import panorama_inputs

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
        slices = make_slices(pano, replace(sc, size=net.slice_size))
        out.append({"slices": slices, "tiles": tiles, "angles": angles, "negative": False,
                    "truth": truth, "heading": heading, "S": rec.tile_size, "mpp": rec.meters_per_pixel})
        ring = [t for t in (pools or {}).get((rec.city, rec.query_id), []) if t.kind == "ring"]
        if ring:
            t = ring[int(np.random.default_rng([int(conf.val_seed), len(out)]).integers(len(ring)))]
            out.append({"slices": slices, "tiles": rotated_tiles(read_image(t.path, "tile"), angles, net.tile_size),
                        "angles": angles, "negative": True})
    return out


def evaluate(model, vset, net, device="cpu") -> dict:
    """Median slice scene-position error (m), share < 3 m, median heading error (deg); for a
    whole-panorama net the same keys hold the camera position error."""
    from slicecli.learned.ccvpe.estimator import predict_slices, restore

    if not vset:
        return {}
    model.eval()
    errs, oris, p_pos, p_neg = [], [], [], []
    for v in vset:
        xy, az, _, p_nm = predict_slices(model, v["slices"], v["tiles"], device, no_match=True)
        if v.get("negative"):
            p_neg.append(p_nm)
            continue
        p_pos.append(p_nm)
        n = len(v["angles"])
        pts, hd = restore(xy, az, v["angles"], n, v["S"], net)
        errs.append(np.hypot(*(pts - v["truth"]).T) * v["mpp"])
        d = np.abs(hd - v["heading"]) % 360.0
        oris.append(np.minimum(d, 360.0 - d))
    m = slice_metrics(errs, oris)
    if net.no_match:  # shares of slices the no-match bin gets right (p < 0.5: "in this tile")
        m["pos_matched"] = float(np.mean(np.concatenate(p_pos) < 0.5))
        if p_neg:
            m["neg_rejected"] = float(np.mean(np.concatenate(p_neg) >= 0.5))
    return m


# --------------------------------------------------------------------------------------------
class CCVPEFamily(PanoramaFamily):
    """The CCVPE family on :func:`slicecli.learned.trainer.train`: AdamW with a cosine learning
    rate per epoch; a step sees the slices (or the whole panorama) of ``batch_panos`` panoramas."""

    what = "slice net"

    def __init__(self, net, conf: CCVPETrainConf, init=None):
        if net.ground == "panorama" and conf.supervision != "camera":
            raise SlicecliError("a whole-panorama network (ground = panorama) predicts the camera: "
                                "train it with --supervision camera")
        self.net, self.conf, self.slicing, self.init = net, conf, conf.slicing(), init

    def model_config(self):
        return self.net.to_dict()

    def build_model(self, device):
        from slicecli.learned.ccvpe.model import CCVPENet

        model = CCVPENet(self.net)
        if self.init:
            load_init(model, self.init)
        return model.to(device)

    def make_optimizer(self, model):
        return make_optimizer(model, self.conf)

    def lr_at(self, epoch):
        return lr_at(self.conf, epoch)

    def load_records(self, root, cities, split, val_split):
        """The panoramas (the trainer's default) and, for a no-match net with ``neg_share``, the
        hard-negative pools of the training and validation panoramas."""
        records, vrecords = super().load_records(root, cities, split, val_split)
        self.pools, self.val_pools = {}, {}
        c = self.conf
        if self.net.no_match and c.neg_share > 0:
            self.pools = c.negative_pools(root, cities, split)
            if vrecords:
                self.val_pools = c.negative_pools(root, cities, val_split, near_misses=False)
        return records, vrecords

    def validation_set(self, records):
        return validation_set(records, self.conf, self.net, getattr(self, "val_pools", None))

    def prepare(self, records, step):
        """The step's samples (numpy): decoded panoramas cut into slices with their tiles and targets."""
        from slicecli.learned.ccvpe.data import panorama_sample, slice_samples

        c, net = self.conf, self.net
        if net.ground == "panorama":
            return [panorama_sample(records[i], net, rotation=rot, shift_frac=c.shift_frac, rng=r)
                    for i, rot, r in step]
        samples = [slice_samples(records[i], self.slicing, net, rotation=rot, supervision=c.supervision,
                                 shift_frac=c.shift_frac, rng=r, scene_size=c.scene_size) for i, rot, r in step]
        if net.no_match:
            from slicecli.learned.ccvpe.negatives import add_match_targets

            pools = getattr(self, "pools", {})
            for (i, _, r), smp in zip(step, samples):
                rec = records[i]
                add_match_targets(smp, (rec.cam_x, rec.cam_y), rec.tile_size, net,
                                  pool=pools.get((rec.city, rec.query_id)), share=c.neg_share,
                                  retrieval_share=c.neg_retrieval_share, shift_frac=c.shift_frac, rng=r)
        return samples

    def step(self, model, optimizer, records, step, device):
        return train_step(model, optimizer, batch_tensors(step) if step else None, self.conf, self.stepper)

    def steps_per_epoch(self, records):
        n = min(len(records), self.conf.panos_per_epoch or len(records))
        return math.ceil(n / self.conf.batch_panos)

    def epoch_steps(self, records, epoch):
        return super().epoch_steps(records, epoch)[:self.steps_per_epoch(records)]

    def evaluate(self, model, vset, device, epoch):
        return evaluate(model, vset, self.net, device)

    def epoch_metrics(self, model, epoch, train_m, val_m, seconds, steps):
        metrics = {"epoch": epoch, "train": train_m, "val": val_m, "seconds": seconds,
                   "parameters": n_parameters(model), "ground": self.net.ground}
        what = "camera" if self.net.ground == "panorama" else "slice"
        line = slice_line(epoch, self.conf.epochs, train_m, val_m, what)
        if "pos_matched" in val_m:
            line += f"; val positives matched {100 * val_m['pos_matched']:.1f} %"
            if "neg_rejected" in val_m:
                line += f", negatives rejected {100 * val_m['neg_rejected']:.1f} %"
        return metrics, line


def load_init(model, path):
    """Load the weights of the ccvpe checkpoint ``path`` into ``model``: the same network up to
    its name and the no-match head, which may be new (it keeps its fresh initialisation);
    anything else missing, unexpected or of another shape is an error."""
    from slicecli.learned.ccvpe.model import ccvpe_conf_of
    from slicecli.learned.checkpoint import extract_state_dict, read_checkpoint

    obj = read_checkpoint(path)
    c = obj.get("config") if isinstance(obj, dict) else None
    if isinstance(c, dict) and isinstance(c.get("model"), dict) and c["model"].get("name") == "slice-loc":
        raise SlicecliError("a Slice-Loc checkpoint: --init is for --config slice-loc with those "
                            "(ccvpe configs start from a ccvpe checkpoint)", path=path)
    try:
        conf = ccvpe_conf_of(obj)
    except SlicecliError as exc:
        raise SlicecliError(f"--init: bad config in checkpoint: {exc}", path=path) from None
    same = {"name", "no_match"}
    if conf is not None:
        diff = [k for k, v in conf.to_dict().items() if k not in same and model.conf.to_dict().get(k) != v]
        if diff:
            raise SlicecliError(f"--init: the checkpoint's network differs in {', '.join(diff)}", path=path)
    try:
        res = model.load_state_dict(extract_state_dict(obj, path), strict=False)
    except RuntimeError as exc:
        raise SlicecliError(f"--init: {str(exc).splitlines()[0]}", path=path) from None
    bad = list(res.unexpected_keys) + [k for k in res.missing_keys if not k.startswith("head_match.")]
    if bad:
        raise SlicecliError(f"--init: weights missing or unexpected: {', '.join(bad[:4])}", path=path)
    return res.missing_keys


def main(root, cities, split, val_split, out, *, config: str = "tiny", sets: dict | None = None, init=None,
         resume: bool = False, threads: int | None = None, device: str = "cpu", progress: bool = True,
         console=None, amp: str | None = None, workers: int = 0) -> dict:
    """Train; returns the last epoch's metrics. ``sets``: ``--set`` overrides of the model
    config and the CCVPETrainConf (``supervision``, ``epochs``, ``seed`` are CCVPETrainConf fields);
    ``device``: cpu (deterministic), cuda..., or auto (CUDA when available). ``init`` is the
    Slice-Loc family's, here a ccvpe checkpoint to start from (:func:`load_init`; not on resume)."""
    from slicecli.learned.ccvpe.model import CCVPEConf, make_conf

    out = Path(out)
    m_over, t_over = split_overrides(dict(sets or {}))
    ckpt, net, tconf, start_epoch = resume_state(out, resume, CCVPEConf.from_dict, CCVPETrainConf, t_over)
    if ckpt is None:
        net, tconf = make_conf(config, m_over), CCVPETrainConf(**t_over)
    family = CCVPEFamily(net, tconf, None if ckpt is not None else init)
    return train(family, root, cities, split, val_split, out, ckpt=ckpt, start_epoch=start_epoch, threads=threads,
                 device=resolve_device(device), progress=progress, console=console, amp=amp, workers=workers)
