from __future__ import annotations

import click


@click.command("run")
@click.argument("recipe")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Study directory.")
@click.option("--set", "sets", multiple=True, metavar="SECTION.KEY=VALUE",
              help="Override a recipe setting, repeatable (e.g. --set synth.seed=3).")
@click.option("--print-report/--no-print-report", default=True, show_default=True,
              help="Print report.md's tables when done.")
def run(recipe, out, sets, print_report):
    """Run a study recipe (TOML): synth -> retrieve -> localize -> report, skipping finished stages.

    RECIPE: a TOML file, or a shipped recipe's name (sample, synth-city, ...: slicecli models lists them)."""
    from pathlib import Path

    from rich.console import Console

    from slicecli.recipe import main

    con = Console(stderr=True, highlight=False, soft_wrap=True)
    rdir = main(recipe, out, sets, console=con)
    con.print(f"report: {Path(rdir) / 'report.md'}")
    if print_report:
        click.echo(terminal_report((Path(rdir) / "report.md").read_text(), Path(rdir)))


def terminal_report(text: str, rdir) -> str:
    """report.md as printed: the markdown as it is (wide tables stay readable), each picture as
    the path of its file (a terminal cannot show it)."""
    import re

    pic = re.compile(r"^\s*!\[(?P<alt>[^\]]*)\]\((?P<src>[^)]+)\)\s*$")
    lines = []
    for ln in text.splitlines():
        m = pic.match(ln)
        lines.append(f"- {m['alt']}: {rdir / m['src']}" if m else ln)
    return "\n".join(lines)
