"""``slicecli train``: train learned models (``slice``: a slice-pose network of either learned
family, :mod:`slicecli.learned.families`;
``retrieval``: the Sample4Geo-style retrieval encoder)."""

from __future__ import annotations

import click

from slicecli.commands.options import layout_option

AMP_HELP = ("Mixed precision: bf16 (CUDA, or a CPU with bf16 units) or fp16 (CUDA only, with a grad scaler) "
            "[default: fp32].")
WORKERS_HELP = "DataLoader worker processes decoding and augmenting the training images (0: in this process)."


def distributed_options(f):
    """``--amp`` and ``--workers`` of both trainers."""
    f = click.option("--workers", type=click.IntRange(min=0), default=0, show_default=True, help=WORKERS_HELP)(f)
    return click.option("--amp", type=click.Choice(["bf16", "fp16"]), default=None, help=AMP_HELP)(f)


def rank_console():
    """The trainers' stderr console: quiet on every rank but 0 under torchrun (one-line errors still
    come from every rank), so a distributed run prints once."""
    from rich.console import Console

    from slicecli.learned.distributed import env_rank

    return Console(stderr=True, highlight=False, soft_wrap=True, quiet=env_rank() != 0)


def run_options(amp, workers) -> dict:
    """The trainers' ``amp`` / ``workers`` arguments that differ from their defaults (a family's
    ``main`` without them keeps working)."""
    return {k: v for k, v in (("amp", amp), ("workers", workers)) if v}


@click.group("train")
def train():
    """Train learned models on a dataset in the VIGOR layout (needs torch)."""


@train.command("slice")
@click.option("--root", type=click.Path(file_okay=False), required=True, help="Dataset root (VIGOR, DReSS-D or table layout, with depth).")
@click.option("--city", "cities", multiple=True, required=True, help="City folder under --root; repeatable.")
@click.option("--split", default="same_area_train", show_default=True, help="Training split (name or file).")
@click.option("--val-split", default="same_area_test", show_default=True,
              help="Held-out split for the per-epoch validation metric ('none' to skip).")
@click.option("--config", "config", type=click.Choice(["tiny", "tiny-pano", "tiny-match", "paper", "slice-loc", "bev-net"]), default="tiny",
              show_default=True,
              help="Named network config (tiny: pure torch, CPU; tiny-pano: the same on the whole panorama, the "
                   "single-shot baseline; tiny-match: tiny with the no-match output, trained on hard negatives; paper: EfficientNet-B0 (efficientnet-pytorch), 512 px; slice-loc: the published Slice-Loc model; bev-net: learned features for bev's BEV search, CPU).")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Override a network or training setting, e.g. --set lr=0.001 --set orientation_bins=16.")
@click.option("--supervision", type=click.Choice(["scene", "camera"]), default=None,
              help="Target of each slice: its scene position from depth (the paper's) or the camera (ablation) "
                   "[default: scene; camera for tiny-pano].")
@click.option("--epochs", type=int, required=True, help="Number of epochs (with --resume: the new total).")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Checkpoint W.pt, rewritten every epoch.")
@click.option("--resume", is_flag=True, help="Continue from --out (its config wins over --config/--set).")
@click.option("--init", "init", type=click.Path(dir_okay=False), default=None,
              help="slice-loc: start from this Slice-Loc checkpoint (a released model.pt or ours), loaded strictly; "
                   "ccvpe configs: from a ccvpe checkpoint of the same shape (the no-match head of tiny-match "
                   "may be new).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--threads", type=int, default=None, help="CPU threads for torch (default: torch's).")
@click.option("--device", default="cpu", show_default=True,
              help="cpu (bitwise reproducible), cuda[:N], or auto (CUDA when available; seeded, not bitwise).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
@distributed_options
@layout_option
def slice_(root, cities, split, val_split, config, sets, supervision, epochs, out, resume, init, seed, threads, device,
           no_progress, amp, workers):
    """Train the slice-pose network; a checkpoint and a validation line after every epoch.

    --config slice-loc trains the published Slice-Loc architecture with the public losses
    (InfoNCE at six levels, heatmap cross-entropy, orientation; Adam 1e-4 halved per epoch).

    Under torchrun (torchrun --nproc_per_node N -m slicecli train slice ...) the ranks share every
    step of the global batch (batch_panos, divisible by N); rank 0 validates and writes --out."""
    from slicecli.config import parse_kv

    con = rank_console()
    overrides = parse_kv(sets, "--set")
    supervision = supervision or ("camera" if config == "tiny-pano" else "scene")
    for k, v in (("supervision", supervision), ("epochs", epochs), ("seed", seed)):
        overrides.setdefault(k, v)
    from slicecli.learned.families import trainer_for

    tr = trainer_for(config, out if resume else None)
    m = tr.main(root, cities, split, val_split, out, config=config, sets=overrides, init=init, resume=resume,
                threads=threads, device=device, progress=not no_progress, console=con, **run_options(amp, workers))
    val = m.get("val") or {}
    if val:
        what = "camera" if m.get("ground") == "panorama" else "slice scene-position"
        con.print(f"final: median {what} error {val['median_err_m']:.2f} m "
                  f"({100 * val['share_lt3m']:.1f} % < 3 m), median heading error {val['median_ori_deg']:.1f} deg")
    con.print(f"wrote {out}")


@train.command("retrieval")
@click.option("--root", type=click.Path(file_okay=False), required=True, help="Dataset root (VIGOR, DReSS-D or table layout).")
@click.option("--city", "cities", multiple=True, required=True, help="City folder under --root; repeatable.")
@click.option("--split", default="same_area_train", show_default=True, help="Training split (name or file).")
@click.option("--val-split", default="same_area_test", show_default=True,
              help="Held-out split: R@1/5/10/1% of its queries against all tiles of the city ('none' to skip).")
@click.option("--val-city", "val_cities", multiple=True,
              help="Validate on this city (repeatable) instead of the training cities: one never trained on.")
@click.option("--val-root", type=click.Path(file_okay=False), default=None,
              help="Dataset root of --val-city (default: --root).")
@click.option("--config", "config", type=click.Choice(["tiny", "polar-tiny", "polar-tiny-dss", "paper"]), default="tiny",
              show_default=True,
              help="Named config (tiny: pure torch, CPU; polar-tiny: the tile polar-resampled onto the panorama's "
                   "azimuth grid, two backbones, layout-keeping head, CPU; polar-tiny-dss: the same network with "
                   "Sample4Geo's hard negatives mined from the model, meant to fine-tune with --set "
                   "init=retrieval_polar_tiny; paper: Sample4Geo's convnext_base, documented, not runnable here).")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Override a setting, e.g. --set lr=0.001 --set gps_sampling=false --set limit=8.")
@click.option("--epochs", type=int, required=True, help="Number of epochs (with --resume: the new total).")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Checkpoint W.pt, rewritten every epoch.")
@click.option("--resume", is_flag=True, help="Continue from --out (its config wins over --config/--set).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--threads", type=int, default=None, help="CPU threads for torch (default: torch's).")
@click.option("--no-progress", is_flag=True, help="No progress bars.")
@distributed_options
@layout_option
def retrieval(root, cities, split, val_split, val_cities, val_root, config, sets, epochs, out, resume, seed, threads,
              no_progress, amp, workers):
    """Train the retrieval encoder (Sample4Geo recipe); a checkpoint and a validation line per epoch.

    Use it with: slicecli retrieve --encoder learned --weights W.pt ...

    Under torchrun the ranks share every step (batch_size, divisible by the number of ranks)."""
    from slicecli.config import parse_kv
    from slicecli.retrieval import train as retrieval_train

    con = rank_console()
    overrides = parse_kv(sets, "--set")
    overrides.setdefault("epochs", epochs)
    if not resume:
        overrides.setdefault("seed", seed)
    m = retrieval_train.main(root, cities, split, val_split, out, config=config, sets=overrides, resume=resume,
                             threads=threads, progress=not no_progress and con.quiet is False, console=con,
                             val_root=val_root, val_cities=val_cities, **run_options(amp, workers))
    val = m.get("val") or {}
    if val:
        con.print(f"final: val R@1 {val['R@1']:.2f}  R@5 {val['R@5']:.2f}  R@10 {val['R@10']:.2f}  "
                  f"R@1% {val['R@1%']:.2f} (k={val['R@1%_k']}, {val['queries']} queries x {val['tiles']} tiles)")
    con.print(f"wrote {out}")
