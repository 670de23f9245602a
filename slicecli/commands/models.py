"""``slicecli models``: the shipped models (name, family, size, how to use it, the card's summary)
and whether each one's model-card REFERENCE check passes on this machine."""

from __future__ import annotations

import click


@click.command("models")
@click.argument("names", nargs=-1)
@click.option("--check/--no-check", default=True, show_default=True,
              help="Run each model card's REFERENCE check on the bundled sample (~15 s in all on 2 cores).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of the table.")
def models(names, check, as_json):
    """The shipped models, usable by name wherever a weights path is (weights=bev_net), and the
    shipped recipes (slicecli run NAME)."""
    import json
    import sys

    from slicecli.models import MODELS, get_model, recipes

    chosen = [get_model(n) for n in names] or list(MODELS.values())
    checks = {}
    if check:
        from slicecli.models.reference import check as run_check

        for m in chosen:
            if not as_json:
                click.echo(f"checking {m.name} against its card ...", err=True)
            checks[m.name] = run_check(m.name)
    rows = [{"name": m.name, "family": m.family, "use": m.use, "bytes": m.path.stat().st_size if m.path.is_file() else None,
             "path": str(m.path), "card": str(m.card), "summary": m.summary(),
             "reference": None if m.name not in checks else {"ok": checks[m.name].ok, "detail": checks[m.name].detail,
                                                             "seconds": round(checks[m.name].seconds, 2)}}
            for m in chosen]
    shipped = {k: str(v) for k, v in recipes().items()}
    if as_json:
        click.echo(json.dumps({"models": rows, "recipes": shipped}, indent=2))
    else:
        _print(rows, shipped)
    if any(r["reference"] and not r["reference"]["ok"] for r in rows):
        sys.exit(1)  # a model that does not reproduce its card here is worth a non-zero exit


def _print(rows, shipped):
    """A narrow table (name, family, size, the check) and, below it, each model's summary and use:
    the long texts stay readable in an 80-column terminal."""
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    t = Table(title="shipped models (a name works wherever a weights path does)")
    for col in ("name", "family", "size", "REFERENCE check here"):
        t.add_column(col, overflow="fold")
    for r in rows:
        ref = r["reference"]
        verdict = ("not run (--check)" if ref is None else
                   f"[green]pass[/] ({ref['seconds']:.0f} s)" if ref["ok"] else f"[red]FAIL[/]: {escape(ref['detail'])}")
        size = "missing" if r["bytes"] is None else f"{r['bytes'] / 1e6:.2f} MB"
        t.add_row(r["name"], r["family"], size, verdict)
    con = Console(highlight=False, soft_wrap=True)
    con.print(t)
    for r in rows:
        con.print(f"[bold]{r['name']}[/]: {escape(r['summary'])}\n    use: {escape(r['use'])}")
    con.print("recipes (slicecli run NAME --out DIR): " + ", ".join(shipped))
