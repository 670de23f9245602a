"""One tiny training run on the one loop for tests/learned/test_distributed.py, started once per
rank with torchrun's environment (or without it: one process).

    python _ddp_worker.py ccvpe|retrieval OUT EPOCHS [resume]

The families are the real ones (data, network, losses, shares, sharding) with plain SGD instead
of AdamW: SGD's update is linear in the gradient, so the weights of two runs differ by lr times
their gradients' rounding differences, which the test bounds; Adam's first update is about
lr * sign(g), so a gradient that is zero but for rounding (a bias before a normalisation) flips
by 2 lr and no float tolerance separates a correct run from a broken one.

Writes OUT (rank 0) and OUT.rank<r>.json: the panoramas / pairs this rank prepared per step, its
loss terms per step (its shares, before they are summed over the ranks; null: no samples) and,
for one process, every step's largest weight change per tensor (the test's gradient magnitudes).
"""
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"
SMALL = dict(tile_size=32, slice_size=16, out_size=32, widths=(8, 8, 16, 16), depths=(1, 1, 1, 1), expand=2,
             levels=(1, 2, 3), descriptor_dim=8, orientation_bins=4, decoder_width=8)
RETRIEVAL = dict(limit=6, val_limit=4, batch_size=4, pano_size=(32, 64), tile_size=32, widths=(8, 8), depths=(1, 1),
                 dim=16, groups=4, gps_sampling=False)


class Probe:
    """SGD, and what each step prepared and changed."""

    def make_optimizer(self, model):
        self.sizes, self.changes, self.snapshots, self.terms = [], [], [], []
        return torch.optim.SGD(model.parameters(), lr=self.conf.lr)

    def step(self, model, optimizer, records, step, device):
        before = {k: v.detach().clone() for k, v in model.state_dict().items()}
        terms = super().step(model, optimizer, records, step, device)
        self.terms.append(terms)
        self.changes.append({k: float((v - before[k]).abs().max()) for k, v in model.state_dict().items()})
        self.snapshots.append({k: v.detach().clone() for k, v in model.state_dict().items()})
        return terms


def family(kind):
    if kind == "ccvpe":
        from slicecli.learned.ccvpe.model import make_conf
        from slicecli.learned.ccvpe.train import CCVPEFamily, CCVPETrainConf

        class Fam(Probe, CCVPEFamily):
            def prepare(self, records, step):
                self.sizes.append(len(step))
                return super().prepare(records, step)

        return Fam(make_conf("tiny", SMALL), CCVPETrainConf(epochs=2, limit=3, batch_panos=2, lr=0.05,
                                                             slices=4))
    from rich.console import Console

    from slicecli.retrieval.net import make_conf
    from slicecli.retrieval.train import RetrievalFamily

    class Fam(Probe, RetrievalFamily):
        def prepare(self, records, step):
            out = super().prepare(records, step)
            self.sizes.append(0 if out[0] is None else len(out[0]))
            return out

    return Fam(make_conf("tiny", {**RETRIEVAL, "epochs": 2, "lr": 0.05}), progress=False, console=Console(quiet=True))


def main(kind, out, epochs, resume=False):
    """Train; returns the family (with its ``sizes``, ``changes`` and ``snapshots`` per step)."""
    from slicecli.learned.checkpoint import read_checkpoint
    from slicecli.learned.distributed import env_rank
    from slicecli.learned.trainer import train

    fam = family(kind)
    fam.conf.epochs = int(epochs)
    ckpt = read_checkpoint(out) if resume else None
    train(fam, ROOT, ["SynthA"], "same_area_train", "none", out, ckpt=ckpt,
          start_epoch=int(ckpt["epoch"]) + 1 if ckpt else 0, threads=1, progress=False)
    Path(f"{out}.rank{env_rank()}.json").write_text(json.dumps({"sizes": fam.sizes, "changes": fam.changes,
                                                                      "terms": fam.terms}))
    return fam


if __name__ == "__main__":
    main(*sys.argv[1:4], resume=len(sys.argv) > 4)
