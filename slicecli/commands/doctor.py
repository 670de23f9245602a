"""``slicecli doctor``: one screen (or ``--json``) of what this machine has and what slicecli
will use on it, with the reason for each choice (:mod:`slicecli.doctor`)."""

from __future__ import annotations

import click


@click.command("doctor")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (for bug reports).")
def doctor(as_json):
    """The machine (CPU, flags, memory, GPU), the libraries slicecli can use, and per estimator
    whether it runs here and with which device, mode and precision."""
    import json

    from slicecli.doctor import main

    rep = main()
    if as_json:
        click.echo(json.dumps(rep, indent=2))
        return
    _print(rep)


def _print(rep):
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    con = Console(highlight=False, soft_wrap=True)
    m = rep["machine"]
    flags = " ".join(f if on else f"[dim]-{f}[/]" for f, on in m["flags"].items())
    con.print(f"[bold]slicecli {rep['slicecli']}[/] on {m['cpu']} ({m['arch']}, {m['cores']} cores, "
              f"{m['memory_gib']} GiB), Python {m['python']}, {m['os']}")
    con.print(f"CPU flags: {flags}")
    g = rep["gpu"]
    con.print("GPU: " + (", ".join(g["devices"]) if g["cuda"] else f"none ({g['why']})"))
    libs = [f"{d} {v['version']}" if v["ok"] else f"[yellow]{d}: {escape(v['error'])}[/]"
            + (f" ({v['version']})" if v["version"] else "") for d, v in {**rep["packages"], **rep["binaries"]}.items()]
    con.print("libraries: " + "; ".join(libs))
    t = Table(title="estimators on this machine (defaults; --estimator-set changes them)")
    for col in ("estimator", "runs", "device", "mode", "precision", "why"):
        t.add_column(col, overflow="fold")
    for e in rep["estimators"]:
        t.add_row(e["name"], "[green]yes[/]" if e["runs"] else "[red]no[/]", e["device"], e["mode"], e["precision"],
                  escape(e["why"]))
    con.print(t)
    for c in rep["choices"]:
        con.print(f"[bold]{escape(c['what'])}[/]: {escape(c['uses'])} [dim]({escape(c['why'])})[/]")
