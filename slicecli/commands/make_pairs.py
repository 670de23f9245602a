"""``slicecli make-pairs``: (query, reference) pairs for the localization / random-reference studies."""

from __future__ import annotations

import click

from slicecli.commands.options import layout_option


@click.command("make-pairs")
@click.option("--root", type=click.Path(file_okay=False), required=True, help="Dataset root (VIGOR, DReSS-D or table layout).")
@click.option("--city", required=True, help="City directory name.")
@click.option("--split", "split", default="same_area_test", show_default=True,
              help="same_area_train | same_area_test | cross_area, a file name under splits/<City>/, or a path.")
@click.option("--mode", type=click.Choice(["random", "positives"]), default="random", show_default=True,
              help="random: a seeded half with the positive tile, the other half with a random wrong tile "
                   "(never the positive or a semi-positive); positives: every query with its positive.")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the random choice.")
@click.option("--out", type=click.Path(dir_okay=False), required=True,
              help="Pairs CSV to write (query_id,ref_id,rank); input of `localize --pairs`.")
@layout_option
def make_pairs(root, city, split, mode, seed, out):
    """Pairs CSV for `slicecli localize --pairs` (paper: NFA and reference validation)."""
    from slicecli.localize.pairs import main

    res = main(root, city, split, out, mode=mode, seed=seed)
    extra = f" (seed {res.seed})" if res.seed is not None else ""
    click.echo(f"{res.queries} pairs, {res.queries - res.wrong} with the positive tile, {res.wrong} with a "
               f"random wrong tile{extra}; wrote {res.out}")
