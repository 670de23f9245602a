"""The slice-number study (paper Table "Impact of Slice Number"): one localization run of the
positives per slice count n, summarised side by side."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from slicecli.report.markdown import md_table
from slicecli.report.metrics import NEGATIVE_M
from slicecli.report.tables import csv_text

SWEEP_COLUMNS = ("n", "count", "PoR", "loc_mean_m", "loc_median_m", "loc_mean_accepted_m", "ori_median_deg",
                 "share_lt10m", "share_lt10m_accepted", "RoTN", "ms_per_query")


def summarise(runs: dict, tau: float = 0.0) -> list:
    """runs: {n: LOC.csv path}. Returns one dict per n (shares and rates in %)."""
    import pandas as pd

    from slicecli.localize.conf import output_paths

    rows = []
    for n, path in sorted(runs.items()):
        df = pd.read_csv(path, dtype={"query_id": str})
        acc = df["lg_nfa"].astype(float).to_numpy() < tau
        e = df["loc_err_m"].to_numpy(float)
        neg = e > NEGATIVE_M
        tn, fp = int((neg & ~acc).sum()), int((neg & acc).sum())
        meta = json.loads(output_paths(path)["meta"].read_text())
        rows.append({"n": int(n), "count": len(df), "PoR": 100.0 * acc.mean(),
                     "loc_mean_m": float(e.mean()), "loc_median_m": float(np.median(e)),
                     "loc_mean_accepted_m": float(e[acc].mean()) if acc.any() else float("nan"),
                     "ori_median_deg": float(np.median(df["ori_err_deg"])),
                     "share_lt10m": 100.0 * float(np.mean(e < 10.0)),
                     "share_lt10m_accepted": 100.0 * float(np.mean(e[acc] < 10.0)) if acc.any() else float("nan"),
                     "RoTN": 100.0 * tn / (tn + fp) if tn + fp else float("nan"),
                     "ms_per_query": 1e3 * meta["summary"]["seconds_per_pair_median"]})
    return rows


def markdown(rows) -> str:
    """The study's section of report.md: the rows of :func:`summarise` as a table (2 decimals, NaN
    as ``-``)."""
    return ("## Impact of the slice number (positives, bev)\n\nPoR = share accepted (lg NFA < tau); "
            "RoTN: a result > 10 m off is a negative; time = median per query (slicing, estimation, "
            "single-shot baseline and I/O).\n\n" + md_table(rows, SWEEP_COLUMNS) + "\n")


def write(rows, out_dir) -> Path:
    """``out_dir/slices.csv``: the rows of :func:`summarise` (NaN as an empty cell)."""
    from slicecli.atomic import atomic_open

    out = Path(out_dir) / "slices.csv"
    with atomic_open(out) as fh:
        fh.write(csv_text(rows, SWEEP_COLUMNS))
    return out
