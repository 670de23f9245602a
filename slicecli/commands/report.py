"""``slicecli report``: reference validation, localization accuracy and plots in one directory."""

from __future__ import annotations

import click

from slicecli.commands.options import execution_options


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
@click.option("--rerank-model", "rerank_models", type=click.Path(dir_okay=False), multiple=True,
              help="A re-ranking model (calibrate --rerank) whose posterior@K row is added over --loc's candidates; "
                   "repeatable: e.g. one with the GPS distance and one without, side by side.")
@click.option("--tau", type=float, default=0.0, show_default=True, help="Accept iff lg NFA < tau.")
@click.option("--gps-radius-m", type=float, default=None,
              help="Reject tiles farther than this from the GPS fix (default: the retrieval run's own gating, "
                   "whose default radius is 1000 m).")
@click.option("--quarter-margin-m", type=click.FloatRange(min=0), default=None,
              help="The +quarter validation rows: a rank-1 reference is validated iff lg NFA < tau and the "
                   "estimate lies in the tile's central quarter (the square that holds a positive's camera) "
                   "widened by this many metres [default: ReportConf's, 0].")
@click.option("--no-quarter", is_flag=True, help="Leave out the +quarter validation rows.")
@click.option("--html", "html", is_flag=True,
              help="Also write OUT/html/index.html: the tables (sortable), the plots and a failure gallery "
                   "(false positives, false negatives, largest errors, re-ranking changes) with `show` figures; "
                   "self-contained, opens with a double-click.")
@click.option("--gallery-max", type=click.IntRange(min=0), default=50, show_default=True,
              help="--html: at most this many gallery cards per category.")
@execution_options(workers=None, workers_help="--html: processes (local) or actors (ray) drawing the gallery's "
                                              "figures [default: min(4, CPUs)].")
def report(retrieval, loc, gt, out, random_loc, accuracy_loc, tau, gps_radius_m, quarter_margin_m, no_quarter, html,
           gallery_max, execution, rerank_models=()):
    """validation.csv, random_validation.csv, accuracy.csv, plots and report.md (paper figures beside ours)."""
    from slicecli.execution import ExecConf
    from slicecli.report import ReportConf, ReportInputs, main
    from slicecli.report.conf import gallery_execution
    from slicecli.rerank import RerankModel

    for m in rerank_models:
        RerankModel.load(m)  # a bad model fails now, in one line, before any table is read
    ex = ExecConf.from_stage_settings({**gallery_execution().stage_settings(),
                                       **{k: v for k, v in execution.items() if v is not None}})
    if quarter_margin_m is None:  # the default lives in ReportConf alone (importing it here would slow --help)
        quarter_margin_m = ReportConf.quarter_margin_m
    conf = ReportConf(tau=tau, gps_radius_m=gps_radius_m, quarter_margin_m=None if no_quarter else quarter_margin_m,
                      html=html, gallery_max=gallery_max, execution=ex)
    inputs = ReportInputs(retrieval=retrieval, loc=loc, gt=gt, random_loc=list(random_loc), accuracy_loc=accuracy_loc,
                          rerank_models=list(rerank_models))
    d = main(conf, inputs, out)
    click.echo(f"wrote {d}/validation.csv, accuracy.csv{', random_validation.csv' if random_loc else ''}, "
               f"nfa_vs_error.png, theta_hist.png, recall.png, precision_share.png, report.md"
               f"{', html/index.html' if html else ''}")
