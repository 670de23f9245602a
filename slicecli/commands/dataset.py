"""``slicecli dataset``: the table layout's tools -- ``check`` a table folder, ``convert`` a
VIGOR or DReSS-D tree into tables (:mod:`slicecli.datasets.table_tools`)."""

from __future__ import annotations

import click


@click.group("dataset")
def dataset():
    """Table datasets (queries.csv + tiles.csv): check one, convert a VIGOR or DReSS-D tree."""


@dataset.command("check")
@click.argument("folder", type=click.Path(file_okay=False))
@click.option("--headers-only", is_flag=True, help="Read image headers only, do not decode every pixel.")
def check(folder, headers_only):
    """Validate a table folder (or every table folder in FOLDER): one line per problem."""
    from slicecli.datasets.table_tools import check as run_check, table_folders
    from slicecli.errors import SlicecliError

    total = 0
    for d in table_folders(folder):
        problems = run_check(d, decode=not headers_only)
        for p in problems:
            click.echo(p)
        click.echo(f"{d}: {len(problems)} problem{'s' if len(problems) != 1 else ''}", err=True)
        total += len(problems)
    if total:
        err = SlicecliError(f"{total} problem{'s' if total != 1 else ''} found")
        err.exit_code = 1
        raise err


@dataset.command("convert")
@click.option("--from", "layout", type=click.Choice(["vigor", "dress-d"]), required=True, help="Layout of SRC.")
@click.argument("src", type=click.Path(file_okay=False, exists=True))
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Folder for OUT/<City>/ tables.")
@click.option("--city", "cities", multiple=True, help="Only this city (repeatable) [default: every city].")
def convert(layout, src, out, cities):
    """Write queries.csv and tiles.csv (paths relative to them) for a VIGOR or DReSS-D tree."""
    from slicecli.datasets.table_tools import convert as run_convert

    for d in run_convert(src, out, layout=layout, cities=list(cities) or None):
        click.echo(f"wrote {d}/queries.csv, {d}/tiles.csv", err=True)
