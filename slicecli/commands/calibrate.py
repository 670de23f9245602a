"""``slicecli calibrate``: re-fit the background model Q(theta) from null-hypothesis runs."""

from __future__ import annotations

import click


@click.command()
@click.option("--loc", type=click.Path(dir_okay=False), required=True, multiple=True,
              help="Localization CSV of a run with wrong references (e.g. make-pairs --mode random); "
                   "its LOC.slices.csv holds the slice errors. With --rerank: a localization of retrieved "
                   "top-K candidates of a calibration city (localize --retrieval --topk K); repeat it, one per "
                   "city, to calibrate on several (the folds are then the cities).")
@click.option("--out", type=click.Path(dir_okay=False), required=True,
              help="Background-model JSON to write (load with `localize --null`); with --rerank the re-ranking "
                   "model (load with `localize --rerank-model`).")
@click.option("--rerank", is_flag=True,
              help="Fit the re-ranker's posterior P(candidate is the positive | evidence) instead of the null model.")
@click.option("--match", "match", is_flag=True,
              help="Fit the slice-match calibration of an estimator with a match logit (bev-net) on validation "
                   "cities: one --loc per city, each a top-K run (localize --retrieval --topk K); load it with "
                   "--estimator-set calibration=CAL.json (docs/learned.md).")
@click.option("--radius-m", type=float, default=None,
              help="--rerank: agreement radius of a hypothesis, m [default: 5].")
@click.option("--form", type=click.Choice(["listwise", "logistic"]), default="listwise", show_default=True,
              help="--rerank: the posterior's form: listwise (a query's candidates compete for one positive) or "
                   "logistic (each candidate on its own, the form before issue 31); docs/rerank.md.")
@click.option("--without", "without", multiple=True, metavar="FEATURE",
              help="--rerank: leave this feature out of the fit (repeatable): what it adds shows in the out-of-fold "
                   "numbers of a fit with and without it (docs/rerank.md lists the features).")
@click.option("--peak", is_flag=True,
              help="--match: weigh the slices' match_peak (how concentrated the evidence is) beside the logit.")
@click.option("--angle-deg", type=float, default=10.0, show_default=True,
              help="--match: a slice whose point is within this angle of its true viewing direction, seen from "
                   "the true camera, is right (the fit's label).")
@click.option("--retrieval", type=click.Path(dir_okay=False), default=None, multiple=True,
              help="--rerank: the calibration run's RET.csv (one per --loc, in order); with its gps_dist_m the "
                   "GPS distance is a feature.")
@click.option("--target-precision", type=float, default=0.9, show_default=True,
              help="--rerank: the accepted precision the --min-posterior promises (Learn-then-Test).")
@click.option("--delta", type=float, default=0.1, show_default=True,
              help="--rerank: the promise holds with probability >= 1 - delta (for queries drawn like these).")
@click.option("--all", "use_all", is_flag=True,
              help="Use every pair's slice errors, not only those of the wrong references.")
@click.option("--bin-deg", type=float, default=2.0, show_default=True, help="Histogram bin width (deg) of the fit.")
def calibrate(loc, out, use_all, bin_deg, rerank=False, radius_m=None, target_precision=0.9, retrieval=(),
              delta=0.1, match=False, angle_deg=10.0, peak=False, form="listwise", without=()):
    """Fit Q (flat up to x1, then linear down to zero at x0) to slice errors under the null hypothesis.

    Least squares on the theta histogram (the two camera-defining slices of each pair left out);
    prints the fit beside SPEC section 4's constants with the Kolmogorov-Smirnov distance of each
    to the data.
    """
    from slicecli.calibrate import main
    from slicecli.errors import SlicecliError
    from slicecli.nullmodel import BackgroundModel

    if rerank and match:
        raise SlicecliError("--rerank and --match fit different models: give one")
    if rerank:
        return _rerank(loc, out, radius_m, target_precision, retrieval, delta, form, without)
    if without:
        raise SlicecliError("--without names features of the re-ranker: it needs --rerank")
    if match:
        return _match(loc, out, angle_deg, peak)
    if len(loc) != 1:
        raise SlicecliError("the background model is fitted on one run: give one --loc (several: --rerank)")
    loc = loc[0]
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


def _rerank(loc, out, radius_m, target_precision, retrieval, delta, form, without=()):
    from slicecli.calibrate import rerank_main
    from slicecli.errors import SlicecliError

    if radius_m is not None and not radius_m > 0:
        raise SlicecliError("--radius-m must be positive")
    if not 0 < target_precision <= 1:
        raise SlicecliError("--target-precision must be in (0, 1]")
    if not 0 < delta < 1:
        raise SlicecliError("--delta must be in (0, 1)")
    if retrieval and len(retrieval) != len(loc):
        raise SlicecliError(f"{len(retrieval)} --retrieval for {len(loc)} --loc: give one per --loc, in order")
    m = rerank_main(list(loc), out, radius_m=radius_m, target_precision=target_precision,
                    retrieval=list(retrieval) if retrieval else None, delta=delta, form=form, without=without)
    s = m.summary
    click.echo(f"{s['queries']} queries, {s['candidates']} candidates ({s['positives']} positives), "
               f"radius {m.radius_m:g} m, tau {m.tau:g}, {m.form} posterior")
    click.echo(f"{'feature':<18}{'coef':>10}{'mean':>12}{'scale':>12}")
    for f, c, mu, sd in zip(m.features, m.coef, m.mean, m.scale):
        click.echo(f"{f:<18}{c:>10.3f}{mu:>12.4g}{sd:>12.4g}")
    click.echo(f"{'intercept':<18}{m.intercept:>10.3f}")
    folds = f"{s['folds']} folds by {s['folds_by']}"
    click.echo(f"out of fold ({folds}): R@1 {s['oof_R@1']:.1f} %, re-ranked SR@1 {s['oof_SR@1']:.1f} % "
               f"({s['oof_changed']} changed, net {s['oof_net_gain']:+d}); margin "
               f"{'inf (keep rank 1)' if m.margin == float('inf') else f'{m.margin:.4f}'}")
    a, b = m.calibration
    click.echo(f"calibration (Platt, selected candidates): a {a:.3f}, b {b:.3f}; ECE {s['oof_ece_raw']:.3f} -> "
               f"{s['oof_ece']:.3f} (a calibrated posterior: {s['oof_ece_chance']:.3f} by chance), "
               f"Brier {s['oof_brier_raw']:.3f} -> {s['oof_brier']:.3f}")
    share = 100.0 * s["oof_accepted"] / max(s["queries"], 1)
    prec = "" if s["oof_accepted_precision"] is None else f", {s['oof_accepted_precision']:.1f} % of them right"
    click.echo(f"promise: with probability >= {1 - s['delta']:g}, accepted precision >= {100 * target_precision:g} % "
               f"on new queries drawn like these (Learn-then-Test): min posterior {m.min_posterior:.2f}, "
               f"accepting {s['oof_accepted']} of {s['queries']} queries ({share:.1f} %) out of fold{prec}; "
               f"the point estimate alone would take {s['point_min_posterior']:.3f} (approximate: the margin and "
               f"calibration map are fitted on the same selections, docs/rerank.md)")
    for c, r in (s.get("cities") or {}).items():
        p = "-" if r["precision"] is None else f"{r['precision']:.1f} %"
        click.echo(f"  held-out city {c}: SR@1 {r['SR@1']:.1f} %, accepted {r['accepted']} of {r['queries']}, "
                   f"precision {p}")
    click.echo(f"wrote {out}")


def _match(loc, out, angle_deg, peak):
    from slicecli.calibrate import match_main
    from slicecli.estimators.match import MAX_WRONG, MIN_ROTN

    cal = match_main(list(loc), out, angle_deg=angle_deg, peak=peak)
    s = cal.summary
    click.echo(f"{s['slices']} slices of {len(loc)} run(s), {100 * s['right_share']:.1f} % right (within "
               f"{cal.angle_deg:g} deg of their true direction, seen from the true camera)")
    pk = f" {cal.a_peak:+.4f} peak" if peak else ""
    click.echo(f"p(match) = sigmoid({cal.a:.4f} z{pk} {cal.c:+.4f}) (z: the match logit); Brier "
               f"{s['brier_raw']:.4f} -> {s['brier']:.4f}")
    click.echo(f"{'match_threshold':>16}{'positives %':>13}{'wrong %':>9}{'top-1 TPR %':>13}{'top-1 RoTN %':>14}")
    u = s["uncalibrated"]
    click.echo(f"{'uncalibrated':>16}{u['positives']:>13.1f}{u['wrong']:>9.1f}{u['tpr']:>13.1f}{u['rotn']:>14.1f}")
    for r in s["table"]:
        mark = "  <- chosen" if r["match_threshold"] == cal.match_threshold else ""
        click.echo(f"{r['match_threshold']:>16g}{r['positives']:>13.1f}{r['wrong']:>9.1f}{r['tpr']:>13.1f}"
                   f"{r['rotn']:>14.1f}{mark}")
    click.echo(f"rule: the most positives accepted with wrong-place <= {MAX_WRONG:g} % and top-1 RoTN >= "
               f"{MIN_ROTN:g} % (means over the runs)")
    click.echo(f"wrote {out}")
