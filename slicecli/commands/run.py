from __future__ import annotations

import click


@click.command("run")
@click.argument("recipe", type=click.Path(dir_okay=False))
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Study directory.")
@click.option("--set", "sets", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override a recipe setting, repeatable (e.g. --set synth.seed=3).")
@click.option("--print-report/--no-print-report", default=True, show_default=True,
              help="Print report.md's tables when done.")
def run(recipe, out, sets, print_report):
    """Run a study recipe (TOML): synth -> retrieve -> localize -> report, skipping finished stages."""
    from pathlib import Path

    from rich.console import Console

    from slicecli.recipe import main

    con = Console(stderr=True, highlight=False, soft_wrap=True)
    rdir = main(recipe, out, sets, console=con)
    con.print(f"report: {Path(rdir) / 'report.md'}")
    if print_report:
        text = (Path(rdir) / "report.md").read_text()
        # the markdown as it is (wide tables stay readable), without the pictures
        click.echo("\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("![")))
