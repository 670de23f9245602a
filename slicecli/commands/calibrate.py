"""``slicecli calibrate``: re-fit the background model Q(theta) from null-hypothesis runs."""

from __future__ import annotations

import click


@click.command()
@click.option("--loc", type=click.Path(dir_okay=False), required=True,
              help="Localization CSV of a run with wrong references (e.g. make-pairs --mode random); "
                   "its LOC.slices.csv holds the slice errors.")
@click.option("--out", type=click.Path(dir_okay=False), required=True,
              help="Background-model JSON to write (load with `localize --null`).")
@click.option("--all", "use_all", is_flag=True,
              help="Use every pair's slice errors, not only those of the wrong references.")
@click.option("--bin-deg", type=float, default=2.0, show_default=True, help="Histogram bin width (deg) of the fit.")
def calibrate(loc, out, use_all, bin_deg):
    """Fit Q (flat up to x1, then linear down to zero at x0) to slice errors under the null hypothesis.

    Least squares on the theta histogram; prints the fit beside SPEC section 4's constants with
    the Kolmogorov-Smirnov distance of each to the data.
    """
    from rich.console import Console
    from rich.table import Table

    from slicecli.calibrate import main
    from slicecli.errors import SlicecliError
    from slicecli.nullmodel import BackgroundModel

    if not bin_deg > 0:
        raise SlicecliError("--bin-deg must be positive")
    f = main(loc, out, use_all=use_all, bin_deg=bin_deg)
    con = Console(highlight=False, soft_wrap=True)
    t = Table(title=f"Background model: {f.n} slice errors ({'all pairs' if use_all else 'wrong references'})")
    for c in ("model", "x1", "y1", "x2", "y2", "x0", "flat q = y1/int0", "KS distance"):
        t.add_column(c, justify="left" if c == "model" else "right")
    for label, m, ks in (("fitted", f.model, f.ks), ("SPEC 4 (reference)", BackgroundModel.default(), f.ks_default)):
        t.add_row(label, f"{m.x1:.3f}", f"{m.y1:.6g}", f"{m.x2:.3f}", f"{m.y2:.6g}", f"{m.x0:.3f}",
                  f"{m.y1 / m.int0:.6g}", f"{ks:.4f}")
    con.print(t)
    con.print("y1, y2 are unnormalised heights (Q divides by int0); compare the normalised flat density.")
    con.print(f"wrote {out}")
