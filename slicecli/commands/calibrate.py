"""``slicecli calibrate``: re-fit the background model Q(theta) from null-hypothesis runs."""

from __future__ import annotations

import click


@click.command()
@click.option("--loc", type=click.Path(dir_okay=False), required=True,
              help="Localization CSV of a run with wrong references (e.g. make-pairs --mode random); "
                   "its LOC.slices.csv holds the slice errors. With --rerank: a localization of retrieved "
                   "top-K candidates of a calibration city (localize --retrieval --topk K).")
@click.option("--out", type=click.Path(dir_okay=False), required=True,
              help="Background-model JSON to write (load with `localize --null`); with --rerank the re-ranking "
                   "model (load with `localize --rerank-model`).")
@click.option("--rerank", is_flag=True,
              help="Fit the re-ranker's posterior P(candidate is the positive | evidence) instead of the null model.")
@click.option("--radius-m", type=float, default=None,
              help="--rerank: agreement radius of a hypothesis, m [default: 5].")
@click.option("--retrieval", type=click.Path(dir_okay=False), default=None,
              help="--rerank: the calibration run's RET.csv; with its gps_dist_m the GPS distance is a feature.")
@click.option("--target-precision", type=float, default=0.9, show_default=True,
              help="--rerank: the calibrated --min-posterior is the lowest that reaches this accepted precision.")
@click.option("--all", "use_all", is_flag=True,
              help="Use every pair's slice errors, not only those of the wrong references.")
@click.option("--bin-deg", type=float, default=2.0, show_default=True, help="Histogram bin width (deg) of the fit.")
def calibrate(loc, out, use_all, bin_deg, rerank=False, radius_m=None, target_precision=0.9, retrieval=None):
    """Fit Q (flat up to x1, then linear down to zero at x0) to slice errors under the null hypothesis.

    Least squares on the theta histogram (the two camera-defining slices of each pair left out);
    prints the fit beside SPEC section 4's constants with the Kolmogorov-Smirnov distance of each
    to the data.
    """
    from slicecli.calibrate import main
    from slicecli.errors import SlicecliError
    from slicecli.nullmodel import BackgroundModel

    if rerank:
        return _rerank(loc, out, radius_m, target_precision, retrieval)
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


def _rerank(loc, out, radius_m, target_precision, retrieval):
    from slicecli.calibrate import rerank_main
    from slicecli.errors import SlicecliError

    if radius_m is not None and not radius_m > 0:
        raise SlicecliError("--radius-m must be positive")
    if not 0 < target_precision <= 1:
        raise SlicecliError("--target-precision must be in (0, 1]")
    m = rerank_main(loc, out, radius_m=radius_m, target_precision=target_precision, retrieval=retrieval)
    s = m.summary
    click.echo(f"{s['queries']} queries, {s['candidates']} candidates ({s['positives']} positives), "
               f"radius {m.radius_m:g} m, tau {m.tau:g}")
    click.echo(f"{'feature':<14}{'coef':>10}{'mean':>12}{'scale':>12}")
    for f, c, mu, sd in zip(m.features, m.coef, m.mean, m.scale):
        click.echo(f"{f:<14}{c:>10.3f}{mu:>12.4g}{sd:>12.4g}")
    click.echo(f"{'intercept':<14}{m.intercept:>10.3f}")
    click.echo(f"out of fold ({s['folds']} folds): R@1 {s['oof_R@1']:.1f} %, re-ranked SR@1 {s['oof_SR@1']:.1f} % "
               f"({s['oof_changed']} changed, net {s['oof_net_gain']:+d}); margin "
               f"{'inf (keep rank 1)' if m.margin == float('inf') else f'{m.margin:.4f}'}, min posterior "
               f"{m.min_posterior:.4f} (precision >= {100 * target_precision:g} %: {s['oof_accepted']} accepted)")
    click.echo(f"wrote {out}")
