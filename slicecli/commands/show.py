from __future__ import annotations

import click


@click.command()
@click.option("--loc", type=click.Path(dir_okay=False), required=True, help="LOC.csv of `localize` on images.")
@click.option("--query", required=True, help="Query id (panoid).")
@click.option("--ref", default=None, help="Reference tile (default: the query's first row).")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="PNG to write.")
def show(loc, query, ref, out):
    """Figure of one query: slices, scene points, rays, inliers, estimate and truth."""
    from slicecli.show import main

    click.echo(f"wrote {main({}, loc, query, out, ref=ref)}", err=True)
