"""``slicecli report``: reference validation, localization accuracy and plots in one directory."""

from __future__ import annotations

import click


@click.command()
@click.option("--retrieval", type=click.Path(dir_okay=False), required=True,
              help="RET.csv of `slicecli retrieve` (RET.queries.csv and RET.metrics.json beside it).")
@click.option("--loc", type=click.Path(dir_okay=False), required=True,
              help="LOC.csv of `localize --retrieval RET.csv --topk K` (sidecars beside it).")
@click.option("--gt", type=click.Path(dir_okay=False), required=True, help="Ground truth of `slicecli inspect --out`.")
@click.option("--out", type=click.Path(file_okay=False), required=True, help="Report directory.")
@click.option("--random-loc", "random_loc", type=click.Path(dir_okay=False), multiple=True,
              help="LOC.csv of a random-reference run (make-pairs --mode random); repeatable (e.g. test and train).")
@click.option("--accuracy-loc", type=click.Path(dir_okay=False), default=None,
              help="LOC.csv of a positives run for accuracy.csv "
                   "(default: --loc's rows whose reference is the positive).")
@click.option("--tau", type=float, default=0.0, show_default=True, help="Accept iff lg NFA < tau.")
@click.option("--gps-radius-m", type=float, default=None,
              help="Reject tiles farther than this from the GPS fix (default: the retrieval run's own gating, "
                   "whose default radius is 1000 m).")
def report(retrieval, loc, gt, out, random_loc, accuracy_loc, tau, gps_radius_m):
    """validation.csv, random_validation.csv, accuracy.csv, plots and report.md (paper figures beside ours)."""
    from slicecli.report import ReportConf, ReportInputs, main

    conf = ReportConf(tau=tau, gps_radius_m=gps_radius_m)
    inputs = ReportInputs(retrieval=retrieval, loc=loc, gt=gt, random_loc=list(random_loc), accuracy_loc=accuracy_loc)
    d = main(conf, inputs, out)
    click.echo(f"wrote {d}/validation.csv, accuracy.csv{', random_validation.csv' if random_loc else ''}, "
               f"nfa_vs_error.png, theta_hist.png, recall.png, precision_share.png, report.md")
