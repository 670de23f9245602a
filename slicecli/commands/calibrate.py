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

    Least squares on the theta histogram (the two camera-defining slices of each pair left out);
    prints the fit beside SPEC section 4's constants with the Kolmogorov-Smirnov distance of each
    to the data.
    """
    from slicecli.calibrate import main
    from slicecli.errors import SlicecliError
    from slicecli.nullmodel import BackgroundModel

    if not bin_deg > 0:
        raise SlicecliError("--bin-deg must be positive")
    f = main(loc, out, use_all=use_all, bin_deg=bin_deg)
    click.echo(f"{f.n} slice errors ({'all pairs' if use_all else 'wrong references'}; "
               f"2 camera-defining slices per pair left out), {f.bin_deg:g}-deg bins")
    click.echo(f"{'model':<20}{'x1':>9}{'y1':>12}{'x2':>9}{'y2':>12}{'x0':>9}{'y1/int0':>11}{'KS':>8}")
    for label, m, ks in (("fitted", f.model, f.ks), ("SPEC 4 (reference)", BackgroundModel.default(), f.ks_default)):
        click.echo(f"{label:<20}{m.x1:>9.3f}{m.y1:>12.5g}{m.x2:>9.3f}{m.y2:>12.5g}{m.x0:>9.3f}"
                   f"{m.y1 / m.int0:>11.5g}{ks:>8.4f}")
    click.echo("y1, y2 are unnormalised heights (Q divides by int0): compare y1/int0, the normalised flat density; "
               "KS = max |empirical CDF - Q|.")
    click.echo(f"wrote {out}")
