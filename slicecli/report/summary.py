"""A quick look at a localization CSV: acceptance, lg NFA, and errors against a truth file.

The full study (validation tables, accuracy tables, plots) is ``slicecli report``; this is the
one-screen summary printed after a run and by ``make demo``.
"""

from __future__ import annotations

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.report.metrics import NEGATIVE_M

TRUTH_COLUMNS = ("query_id", "x", "y", "heading")


def _read_csv(path, need, kind):
    import pandas as pd

    from slicecli.formats import read_text_table

    read_text_table(path, kind=kind)  # one-line errors for missing/binary/empty files
    try:
        df = pd.read_csv(path, dtype={"query_id": str, "ref_id": str}, keep_default_na=False)
    except Exception as exc:  # pandas' parser errors carry the line in the text
        raise SlicecliError(f"cannot parse {kind} ({str(exc).splitlines()[0]})", path=path) from None
    missing = [c for c in need if c not in df.columns]
    if missing:
        raise SlicecliError(f"missing column(s) {', '.join(missing)}", path=path)
    return df


def summarize(loc, truth=None, meters_per_pixel: float | None = None) -> dict:
    """Summary numbers of LOC.csv; errors when a truth CSV (query_id,x,y,heading in tile px and
    deg) is given, in metres when ``meters_per_pixel`` is known (else px)."""
    from slicecli.formats import LOC_COLUMNS

    df = _read_csv(loc, LOC_COLUMNS, "localization CSV")
    acc = df["accepted"].astype(str).str.lower().isin(["true", "1"]).to_numpy()
    lgn = df["lg_nfa"].astype(float).to_numpy()
    out = {"rows": len(df), "accepted": int(acc.sum()),
           "accepted_pct": 100.0 * acc.mean() if len(df) else 0.0,
           "lg_nfa_median": float(np.median(lgn)) if len(df) else float("nan")}
    if truth is None:
        return out
    tdf = _read_csv(truth, TRUTH_COLUMNS, "truth CSV")
    tdf = tdf.drop_duplicates("query_id").set_index("query_id")
    unknown = sorted(set(df["query_id"]) - set(tdf.index))
    if unknown:
        raise SlicecliError(f"{len(unknown)} query id(s) of {loc} are not in the truth file "
                            f"(first: {unknown[0]})", path=truth)
    t = tdf.loc[df["query_id"]]
    scale = meters_per_pixel or 1.0
    err = np.hypot(df["x"].to_numpy(float) - t["x"].to_numpy(float),
                   df["y"].to_numpy(float) - t["y"].to_numpy(float)) * scale
    d = np.abs(df["heading"].to_numpy(float) - t["heading"].to_numpy(float)) % 360.0
    ori = np.minimum(d, 360.0 - d)
    out["unit"] = "m" if meters_per_pixel else "px"
    out["errors"] = {}
    for name, m in (("all", np.ones(len(df), bool)), ("accepted", acc)):
        e, o = err[m], ori[m]
        out["errors"][name] = {"count": int(m.sum()),
                     "loc_mean": float(e.mean()) if m.any() else float("nan"),
                     "loc_median": float(np.median(e)) if m.any() else float("nan"),
                     "ori_mean_deg": float(o.mean()) if m.any() else float("nan"),
                     "ori_median_deg": float(np.median(o)) if m.any() else float("nan"),
                     "share_gt10m": float(np.mean(e > NEGATIVE_M)) if (m.any() and meters_per_pixel) else float("nan")}
    if meters_per_pixel:
        neg = err > NEGATIVE_M
        tn, fp = int((neg & ~acc).sum()), int((neg & acc).sum())
        out["RoTN"] = 100.0 * tn / (tn + fp) if tn + fp else float("nan")
        out["TN"], out["FP"] = tn, fp
    return out


def print_summary(s: dict, console=None):
    from rich.console import Console
    from rich.table import Table

    con = console or Console()
    con.print(f"[bold]{s['rows']}[/] localizations, [bold]{s['accepted']}[/] accepted "
              f"({s['accepted_pct']:.1f} %), median lg NFA {s['lg_nfa_median']:.2f}")
    if "errors" not in s:
        return
    u = s["unit"]
    tab = Table(title="errors against the truth")
    for col in ("rows", "count", f"loc mean ({u})", f"loc median ({u})", "ori mean (deg)",
                "ori median (deg)", "share > 10 m"):
        tab.add_column(col, justify="right")
    for name in ("all", "accepted"):
        r = s["errors"][name]
        tab.add_row(name, str(r["count"]), f"{r['loc_mean']:.2f}", f"{r['loc_median']:.2f}",
                    f"{r['ori_mean_deg']:.2f}", f"{r['ori_median_deg']:.2f}",
                    "-" if np.isnan(r["share_gt10m"]) else f"{100 * r['share_gt10m']:.1f} %")
    con.print(tab)
    if "RoTN" in s:
        con.print(f"failure detection (error > 10 m is a negative): TN {s['TN']}, FP {s['FP']}, "
                  f"RoTN {s['RoTN']:.1f} %")
