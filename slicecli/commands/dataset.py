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
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def check(folder, headers_only, no_progress):
    """Validate a table folder (or every table folder in FOLDER): one line per problem."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from slicecli.datasets.table_tools import check as run_check, table_folders
    from slicecli.errors import SlicecliError

    total = 0
    for d in table_folders(folder):
        rows = sum(max(0, len((d / f).read_bytes().splitlines()) - 1) for f in ("tiles.csv", "queries.csv")
                   if (d / f).is_file())
        bar = None if no_progress else Progress(TextColumn(f"checking {d.name}"), BarColumn(), MofNCompleteColumn(),
                                                TimeRemainingColumn(), console=Console(stderr=True), transient=True)
        if bar:
            with bar:
                task = bar.add_task("", total=rows)
                problems = run_check(d, decode=not headers_only, progress=lambda n, b=bar, t=task: b.advance(t, n))
        else:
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
