"""Stage: report -- reference validation, localization accuracy and plots in one directory.

Entry point :func:`main` ``(conf, inputs, out_dir) -> out_dir``. Inputs: a retrieval run
(``RET.csv`` + ``RET.queries.csv`` [+ ``RET.metrics.json``]), a localization run over its top-K
(``LOC.csv`` + sidecars ``.slices.csv``, ``.poses.csv``, ``.single.csv``, ``.meta.json``), the
ground truth of ``slicecli inspect`` and optionally random-reference runs (``make-pairs --mode
random`` -> ``localize --pairs``). Outputs (all written together and atomically: a failure
leaves an earlier report untouched):

``validation.csv``  ``method,TP,FP,TN,FN,PoTN,RoTN,F1,Acc,R@1,avg_m,SR@1,LS@10m,LS@5m`` -- retrieved-reference
    validation (SPEC 6, paper table "Retrieved Reference Validation"). Positive = the selected
    reference is the query's positive tile. TP = right & accepted, FP = wrong & accepted,
    TN = wrong & rejected, FN = right & rejected; PoTN = TN/(TN+FN), RoTN = TN/(TN+FP),
    F1 = 2 PoTN RoTN/(PoTN+RoTN), Acc = (TP+TN)/all, R@1 = TP/(TP+FP), avg_m = mean geographic
    error of the accepted ones (rates in %; 0/0 is NaN, printed ``-``).

    * ``Retrieval``: the rank-1 tile, always accepted (R@1 = the raw retrieval R@1).
    * ``GPS``: the rank-1 tile, rejected when the retrieval run flagged it (``gps_rejected`` of
      RET.queries.csv) -- or, with an explicit ``gps_radius_m``, when its centre is farther than
      that from the query's GPS fix (``top1_gps_dist_m``).
    * ``Slice-Loc``: the rank-1 pair, accepted iff lg NFA < tau.
    * ``GPS+Slice-Loc``: accepted iff both accept.
    * ``Slice-Loc+quarter``, ``GPS+Slice-Loc+quarter`` (a layout with a positive square, VIGOR; not
      with ``quarter_margin_m`` None): the rows above, also requiring the estimate in the tile's
      central quarter widened by ``quarter_margin_m`` m (:func:`slicecli.report.studies.in_positive_square`).
    * ``Slice-Loc rerank@K`` (LOC.csv with several ranks; K = the largest rank): the candidate of
      :func:`slicecli.rerank.select` (lowest lg NFA, ties by rank), accepted iff lg NFA < tau.
    * ``GPS+Slice-Loc rerank@K``: the GPS-rejected candidates (``gps_ok`` false in RET.csv, or
      ``gps_dist_m`` beyond an explicit radius) are dropped *before* the selection; a query with
      no candidate left keeps its rank-1 tile and is rejected.

    * ``oracle@K``: only ``SR@1`` = % of queries whose positive tile is among their top K
      candidates of LOC.csv; ``oracle-loc@K``: only ``LS@10m`` / ``LS@5m`` = % of queries with
      some top-K candidate whose ``loc_err_m`` is below 10 / 5 m, accepted or not (lg NFA not
      looked at). What a perfect selection (and acceptance) could reach; other cells empty.

    avg_m: rows with a localization use the estimated camera's error ``loc_err_m``; the
    ``Retrieval`` and ``GPS`` rows (no localization) use the haversine distance from the
    retrieved tile's centre (from its name ``satellite_<lat>_<lon>.png``) to the true camera.

    SR@1, LS@10m, LS@5m (SPEC 6, re-ranking; :func:`~slicecli.report.metrics.query_rates`) are
    over ALL queries: the denominator is the number of query ids of RET.queries.csv (= the
    truth's), so a query without a retrieved tile (GPS restrict) or without a LOC.csv candidate
    counts as a miss, while TP..avg_m stay over the queries with a selection. SR@1 = % whose
    selected reference is the positive tile, accepted or not (Retrieval, GPS, Slice-Loc,
    GPS+Slice-Loc: the rank-1 tile, so all four equal the raw R@1 over all queries); LS@X m = %
    accepted with an error below X m, the error of avg_m (``loc_err_m``: the estimate's world
    distance to the camera, whatever tile was selected, so a semi-positive localized within X m
    counts; Retrieval/GPS: the tile-centre distance).

``random_validation.csv``  ``split,PoTN,RoTN,F1,Acc`` per ``--random-loc`` run (rank-1 rows,
    positive = the LOC file's ``positive`` column, accepted = lg NFA < tau).

``accuracy.csv``  the localization study on the pairs whose reference is the positive tile:
    every row of LOC.csv (or of ``inputs.accuracy_loc``) whose ``ref_id`` is the query's
    positive, whatever its rank (one per query). ``count`` = results kept by the row,
    ``PoS`` = count / all (%), errors and shares (%) over the kept ones; ``RoTN`` over all of
    them with negative = localization error > 10 m and rejected = not kept (unfiltered rows keep
    everything: RoTN = 0 when negatives exist, NaN when none).

    * ``Slice-Loc`` filtered false (all) / true (lg NFA < tau); ``Slice-Loc tau-1`` (lg NFA < -1).
    * ``single-shot`` false (all) / true: its ``count`` most confident results (highest
      ``score`` in LOC.single.csv, ties by order) with ``count`` = Slice-Loc's accepted count.
    * ``Slice-Loc step1``: camera = :func:`slicecli.osa.l1_camera` of all slices of LOC.poses.csv,
      heading = their mean (no outlier removal, no filtering). ``Slice-Loc step2``: the robust
      estimate without filtering (= Slice-Loc filtered false; its own row for the ablation table).

Plots: ``nfa_vs_error.png`` (paper Fig. 11), ``theta_hist.png`` (Fig. 8), ``recall.png``,
``precision_share.png`` (precision = R@1 after filtering against accepted share = accepted / all
queries, over every threshold of the Slice-Loc row's lg NFA and, when the localization was re-ranked
by a calibrated model, of the posterior@K row's ``posterior``; the row's own threshold marked, oracle@K as the point
(oracle@K, 100 %)); with posterior rows ``reliability.png`` and ``posterior_selections.csv``
(``method,query_id,ref_id,posterior,right,accepted``: each posterior row's selection per query,
the numbers its ECE / Brier columns come from, so several cities' can be pooled); and
``report.md`` with the tables, the plots and the paper's numbers in separate, labelled tables.
With ``conf.html`` also ``html/`` (:mod:`~slicecli.report.html`, docs/report.md): a self-contained
page of the tables, the plots and a failure gallery (:mod:`~slicecli.report.gallery`).

Modules: :mod:`~slicecli.report.conf` (ReportConf, ReportInputs), :mod:`~slicecli.report.stage`
(main), :mod:`~slicecli.report.tables` (CSV readers, fast and checking, and the writer),
:mod:`~slicecli.report.inputs` (reading and cross-checking the inputs),
:mod:`~slicecli.report.metrics` (SPEC 6), :mod:`~slicecli.report.studies` (the rows of each
table), :mod:`~slicecli.report.plots`, :mod:`~slicecli.report.markdown` (report.md) and
:mod:`~slicecli.report.paper` (the paper's numbers). Beside the stage:
:mod:`~slicecli.report.sweep` (the slice-number study of a recipe's ``[sweep]``) and
:mod:`~slicecli.report.summary` (``slicecli summary``: one screen on one LOC.csv).
"""

from slicecli.report.conf import ReportConf, ReportInputs
from slicecli.report.metrics import (ACCURACY_COLUMNS, LOC_THRESHOLDS_M, LS_THRESHOLDS_M, NEGATIVE_M,
                                     ORI_THRESHOLDS_DEG, QUERY_COLUMNS, RANDOM_COLUMNS, VALIDATION_COLUMNS,
                                     accuracy_row, confusion, f1, most_confident, oracle_rows, precision_curve,
                                     query_rates, selection_metrics)
from slicecli.report.stage import OUTPUTS, main
from slicecli.report.tables import read_table

__all__ = ["ACCURACY_COLUMNS", "LOC_THRESHOLDS_M", "LS_THRESHOLDS_M", "NEGATIVE_M", "ORI_THRESHOLDS_DEG", "OUTPUTS",
           "QUERY_COLUMNS", "RANDOM_COLUMNS", "VALIDATION_COLUMNS", "ReportConf", "ReportInputs", "accuracy_row",
           "confusion", "f1", "main", "most_confident", "oracle_rows", "precision_curve", "query_rates",
           "read_table", "selection_metrics"]
