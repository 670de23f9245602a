"""Stage: train the bev-net family (``slicecli train slice --config bev-net``) on the one training
loop (:mod:`slicecli.learned.trainer`), Siamese-style through bev's own search.

Before the first epoch every training panorama is precomputed once (:mod:`slicecli.learned.bevnet.data`:
its slices' BEVs, its positive tile and ``negatives`` hard negatives at the matching grid), so
an epoch is only the two CNNs and the correlation. Per panorama of a step (RNG ``(seed, e)``
draws the order and the prior's error ``u``, RNG ``(seed, e, i)`` the tile): with probability
``neg_share`` one of its negatives, else its positive tile; each slice's template features are
turned to the ``2 J + 1`` searched headings (bev's window: ``rotation_noise + heading_margin``,
``heading_step_deg`` apart, around the noisy prior), scored at every cell by FFT correlation
(:func:`~slicecli.learned.bevnet.model.score_volume`, bev's NCC), and the scores of all headings
and cells, times the learned ``logit_scale``, and the learned "no match" logit go through one
softmax; the loss is its cross-entropy against the target of
:func:`~slicecli.learned.bevnet.data.targets` (the anchor's cell in the true heading bin, or no
match), averaged over the step's slices (over all ranks' under torchrun).

``supervision = scene`` (the paper's): the cells are the slices' scene points (the camera cell
plus the footprint centroid turned to the candidate heading), so a slice may match a tile whose
edge its camera is beyond; ``camera``: the cells are camera cells.

Validation (per epoch): held-out panoramas against their positive and one ring negative (RNG
``(val_seed, i)``, prior error likewise): the median anchor error (m) of the argmax, the share
< 3 m, the median heading error of the argmax bin (deg), and the shares of positive slices
matched and negative slices rejected (``p(no match)`` < / >= 0.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.learned.distributed import global_sum
from slicecli.learned.negatives import NegativePoolConf
from slicecli.learned.runtime import resolve_device
from slicecli.learned.trainer import (PanoramaFamily, check_panorama_schedule, n_parameters, resume_state, slice_line,
                                      slice_metrics, split_sets, train)


@dataclass
class BevNetTrainConf(NegativePoolConf):
    """Training settings (units: deg, m); the pools' neg_ring, neg_margin, neg_retrieval,
    neg_topk: :class:`~slicecli.learned.negatives.NegativePoolConf`."""

    supervision: str = "scene"  # scene | camera
    epochs: int = 4
    batch_panos: int = 8
    lr: float = 3e-3  # AdamW, cosine to 5 % over `epochs`
    weight_decay: float = 1e-4
    rotation_noise: float = 45.0  # the prior's error, +- deg (as localize --rotation-noise)
    heading_margin: float = 5.0  # as localize's: the searched window is noise + margin
    slices: int = 12
    hfov: float = 90.0
    vfov: float = 90.0
    pitch: float = 30.0
    seed: int = 0
    val_seed: int = 0
    limit: int | None = None
    val_limit: int | None = None
    slices_per_pano: int = 4  # slices of a panorama a step trains on (a seeded subset; the FFTs are the cost)
    neg_share: float = 0.5  # share of a step's panoramas shown a negative tile
    negatives: int = 2  # hard negatives precomputed per panorama
    neg_near: int = 1  # of them retrieval near misses (when neg_retrieval has them), the rest ring neighbours
    neg_mined: str | None = None  # LOC.csv with {city}: Slice-Loc's false positives, the first near misses
    panos_per_epoch: int | None = None

    def __post_init__(self):
        check_panorama_schedule(self)
        if not 0 <= self.neg_share < 1:
            raise SlicecliError("train: neg_share must be in [0, 1)")
        if not 0 <= self.neg_near <= self.negatives:
            raise SlicecliError("train: neg_near must be in [0, negatives]")

    def slicing(self):
        from slicecli.slicing import SliceConf

        return SliceConf(n=self.slices, hfov=self.hfov, vfov=self.vfov, pitch=self.pitch)


def split_overrides(sets: dict):
    """``--set`` pairs -> (model overrides, train overrides); unknown keys are errors."""
    from slicecli.learned.bevnet.model import BevNetConf

    return split_sets(sets, BevNetConf, BevNetTrainConf)


# --------------------------------------------------------------------------------------------
def slice_logits(model, pb, k: int, u: float, conf: BevNetTrainConf, which=None):
    """Logits ``(n, H Sc Sc + 1)`` of one panorama's slices (``which``: their indices, None: all)
    against its tile ``k`` (last: no match), with the targets ``(index (n,), targets() tuple)``
    (module doc)."""
    import torch

    from slicecli.learned.bevnet.data import heading_window, targets, turn
    from slicecli.learned.bevnet.model import normalised_templates, score_volume

    net = model.conf
    dt = next(model.parameters()).dtype
    tf = model.tile_features(torch.from_numpy(pb.tiles[k].astype(np.float32))[None].to(dt))[0]
    mask = torch.from_numpy(pb.mask).to(dt)
    sel = np.arange(len(pb.azimuth)) if which is None else np.asarray(which)
    tmf = model.template_features(torch.from_numpy(pb.templates[sel].astype(np.float32)).to(dt), mask[None])
    Sc = tf.shape[-1]
    J = heading_window(conf.rotation_noise + conf.heading_margin, net.heading_step_deg)
    cands, j_star, anchor, cell, match = targets(pb.cams[k], pb.azimuth[sel], pb.centroid, u, net.heading_step_deg, J,
                                                 Sc, conf.supervision)
    n, H = cands.shape
    tmpl, nm = normalised_templates(tmf.repeat_interleave(H, 0), mask, torch.from_numpy(cands.ravel()))
    # scene cells reach |centroid| beyond the camera cells: the margin of the score volume
    M = int(math.ceil(math.hypot(*pb.centroid))) + 1 if conf.supervision == "scene" else 0
    vol = score_volume(tf, tmpl, nm, M).reshape(n, H, Sc + 2 * M, Sc + 2 * M)
    if M:  # scene cell s = camera cell + the centroid turned to the candidate heading
        d = np.round(turn(pb.centroid, cands)).astype(np.int64)  # (n, H, 2)
        ar = np.arange(Sc)
        rows = torch.from_numpy(ar[None, None, :] - d[..., 1:2] + M)
        cols = torch.from_numpy(ar[None, None, :] - d[..., 0:1] + M)
        ii = torch.arange(n)[:, None, None, None]
        jj = torch.arange(H)[None, :, None, None]
        vol = vol[ii, jj, rows[..., :, None], cols[..., None, :]]
    z = model.logit_scale() * vol.reshape(n, -1)
    logits = torch.cat([z, model.no_match_logit().expand(n, 1)], dim=1)
    idx = np.where(match, j_star * Sc * Sc + cell[:, 1] * Sc + cell[:, 0], H * Sc * Sc)
    return logits, torch.from_numpy(idx), (cands, j_star, anchor, cell, match)


class BevNetFamily(PanoramaFamily):
    """bev-net on :func:`slicecli.learned.trainer.train` (module doc)."""

    what = "bev-net"

    def __init__(self, net, conf: BevNetTrainConf, console=None):
        self.net, self.conf, self.console = net, conf, console
        self.cache, self.val_pools = [], {}

    def model_config(self):
        return self.net.to_dict()

    def build_model(self, device):
        from slicecli.learned.bevnet.model import BevNet

        return BevNet(self.net).to(device)

    def make_optimizer(self, model):
        import torch

        return torch.optim.AdamW(model.parameters(), lr=self.conf.lr, weight_decay=self.conf.weight_decay)

    def lr_at(self, epoch):
        f = 0.5 * (1.0 + math.cos(math.pi * epoch / max(self.conf.epochs, 1)))
        return self.conf.lr * (0.05 + 0.95 * f)

    def _precompute(self, root, cities, split, records, pools, what):
        import time

        from slicecli.datasets import read_split
        from slicecli.learned.bevnet.data import precompute

        heights = {c: float((read_split(root, c, split).info.meta or {}).get("camera_height_m", 2.5)) for c in cities}
        t0 = time.perf_counter()
        out = precompute(records, self.conf.slicing(), self.net, heights, pools, self.conf.negatives, self.conf.seed,
                         near=self.conf.neg_near)
        if self.console is not None:
            self.console.print(f"bev-net: {len(out)} {what} panoramas precomputed in {time.perf_counter() - t0:.0f} s")
        return out

    def load_records(self, root, cities, split, val_split):
        """The panoramas, their hard-negative pools, and the training panoramas precomputed."""
        records, vrecords = super().load_records(root, cities, split, val_split)
        c = self.conf
        pools = c.negative_pools(root, cities, split, mined=c.neg_mined) if c.neg_share > 0 else {}
        self.cache = self._precompute(root, cities, split, records, pools, "training")
        # validation negatives: the ring neighbours of any layout whose tiles have centres (with
        # neg_share = 0, validation scores the positives only, which evaluate handles)
        vpools = c.negative_pools(root, cities, val_split, near_misses=False) if vrecords and c.neg_share > 0 else {}
        self.val_args = (root, cities, val_split, vpools)
        return records, vrecords

    def validation_set(self, records):
        root, cities, val_split, pools = self.val_args
        return self._precompute(root, cities, val_split, records, pools, "validation")

    def steps_per_epoch(self, records):
        n = min(len(records), self.conf.panos_per_epoch or len(records))
        return math.ceil(n / self.conf.batch_panos)

    def epoch_steps(self, records, epoch):
        return super().epoch_steps(records, epoch)[:self.steps_per_epoch(records)]

    def step(self, model, optimizer, records, step, device):
        import torch
        import torch.nn.functional as F

        model.train()
        optimizer.zero_grad(set_to_none=True)
        items = []
        for i, rot, rng in step:
            pb = self.cache[i]
            neg = len(pb.tiles) > 1 and rng.random() < self.conf.neg_share
            which = np.sort(rng.permutation(len(pb.azimuth))[:self.conf.slices_per_pano])
            items.append((pb, int(rng.integers(1, len(pb.tiles))) if neg else 0, rot, which))
        n_all = sum(len(w) for _, _, _, w in items)
        den = global_sum(torch.tensor([float(n_all)], device=device))[0].clamp_min(1.0)
        if not items:
            self.stepper.update(model, optimizer, None)
            return None
        loss, correct, nm_right = 0.0, 0, 0
        with self.stepper.autocast():
            for pb, k, u, which in items:
                logits, idx, tg = slice_logits(model, pb, k, u, self.conf, which)
                loss = loss + F.cross_entropy(logits, idx, reduction="sum") / den
                pred = logits.detach().argmax(dim=1)
                correct += int((pred == idx).sum())
                p_nm = torch.softmax(logits.detach(), dim=1)[:, -1]
                nm_right += int(((p_nm >= 0.5).numpy() == ~tg[4]).sum())
        self.stepper.update(model, optimizer, loss)
        return {"loss": float(loss.detach()), "top1": correct / max(n_all, 1), "match_acc": nm_right / max(n_all, 1),
                "scale": float(model.logit_scale().detach()), "no_match_logit": float(model.no_match_logit().detach())}

    def evaluate(self, model, vset, device, epoch):
        return evaluate(model, vset, self.conf)

    def epoch_metrics(self, model, epoch, train_m, val_m, seconds, steps):
        metrics = {"epoch": epoch, "train": train_m, "val": val_m, "seconds": seconds,
                   "parameters": n_parameters(model), "ground": "slice"}
        line = slice_line(epoch, self.conf.epochs, train_m, val_m, "anchor")
        if "pos_matched" in val_m:
            line += (f"; val positives matched {100 * val_m['pos_matched']:.1f} %, negatives rejected "
                     f"{100 * val_m.get('neg_rejected', float('nan')):.1f} %; scale {train_m.get('scale', 0):.1f}, "
                     f"no-match logit {train_m.get('no_match_logit', 0):.2f}")
        return metrics, line


def evaluate(model, vset, conf: BevNetTrainConf) -> dict:
    """Validation metrics (module doc) over the precomputed held-out panoramas ``vset``."""
    import torch

    if not vset:
        return {}
    model.eval()
    errs, oris, p_pos, p_neg = [], [], [], []
    res = model.conf.res_m
    with torch.no_grad():
        for i, pb in enumerate(vset):
            u = float(np.random.default_rng([int(conf.val_seed), i]).uniform(-conf.rotation_noise, conf.rotation_noise))
            for k in range(min(len(pb.tiles), 2)):
                logits, idx, (cands, _, anchor, _, match) = slice_logits(model, pb, k, u, conf)
                p = torch.softmax(logits, dim=1)[:, -1].numpy()
                if k:
                    p_neg.append(p)
                    continue
                Sc = int(round(math.sqrt((logits.shape[1] - 1) / cands.shape[1])))
                best = logits[:, :-1].argmax(dim=1).numpy()
                j, cy, cx = best // (Sc * Sc), (best // Sc) % Sc, best % Sc
                e = np.hypot(cx - anchor[:, 0], cy - anchor[:, 1]) * res
                h = np.abs((cands[np.arange(len(j)), j] - pb.azimuth + 180.0) % 360.0 - 180.0)
                errs.append(e[match])
                oris.append(h[match])
                p_pos.append(p[match])
    m = slice_metrics(errs, oris)
    m["pos_matched"] = float(np.mean(np.concatenate(p_pos) < 0.5))
    if p_neg:
        m["neg_rejected"] = float(np.mean(np.concatenate(p_neg) >= 0.5))
    return m


def main(root, cities, split, val_split, out, *, config: str = "bev-net", sets: dict | None = None, init=None,
         resume: bool = False, threads: int | None = None, device: str = "cpu", progress: bool = True,
         console=None, amp: str | None = None, workers: int = 0) -> dict:
    """Train; returns the last epoch's metrics. ``sets``: ``--set`` overrides of
    :class:`~slicecli.learned.bevnet.model.BevNetConf` and :class:`BevNetTrainConf`."""
    from slicecli.learned.bevnet.model import BevNetConf

    if init:
        raise SlicecliError("--init: bev-net trains from scratch (its skip path starts at bev's colour matching)")
    out = Path(out)
    m_over, t_over = split_overrides(dict(sets or {}))
    ckpt, net, tconf, start_epoch = resume_state(out, resume, BevNetConf.from_dict, BevNetTrainConf, t_over)
    if ckpt is None:
        net, tconf = BevNetConf.from_dict(m_over), BevNetTrainConf(**t_over)
    family = BevNetFamily(net, tconf, console)
    dev = resolve_device(device)
    if str(dev) != "cpu":  # its precomputed inputs and search are numpy/CPU tensors: a GPU would fail mid-step
        raise SlicecliError(f"bev-net trains on the CPU only (a ~10k-parameter net), not device {dev}: "
                            "use --device cpu")
    return train(family, root, cities, split, val_split, out, ckpt=ckpt, start_epoch=start_epoch, threads=threads,
                 device=dev, progress=progress, console=console, amp=amp, workers=workers)
