from __future__ import annotations

import click


@click.command()
@click.option("--loc", type=click.Path(dir_okay=False), required=True, help="Localization CSV.")
@click.option("--truth", type=click.Path(dir_okay=False), default=None,
              help="Truth CSV query_id,x,y,heading (tile px, deg) for errors.")
@click.option("--mpp", "meters_per_pixel", type=float, default=None,
              help="Metres per tile pixel (errors in m, RoTN at 10 m).")
def summary(loc, truth, meters_per_pixel):
    """One-screen summary of a localization CSV."""
    from slicecli.report.summary import print_summary, summarize

    print_summary(summarize(loc, truth, meters_per_pixel))
