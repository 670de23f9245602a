"""Stage: report -- reference validation, localization accuracy and plots in one directory.

Entry point :func:`main` ``(conf, inputs, out_dir) -> out_dir``. Inputs: a retrieval run
(``RET.csv`` + ``RET.queries.csv`` [+ ``RET.metrics.json``]), a localization run over its top-K
(``LOC.csv`` + sidecars ``.slices.csv``, ``.poses.csv``, ``.single.csv``, ``.meta.json``), the
ground truth of ``slicecli inspect`` and optionally random-reference runs (``make-pairs --mode
random`` -> ``localize --pairs``). Outputs (all written together and atomically: a failure
leaves an earlier report untouched):

``validation.csv``  ``method,TP,FP,TN,FN,PoTN,RoTN,F1,Acc,R@1,avg_m`` -- retrieved-reference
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
    * ``Slice-Loc rerank@K`` (LOC.csv with several ranks; K = the largest rank): the candidate of
      :func:`slicecli.rerank.select` (lowest lg NFA, ties by rank), accepted iff lg NFA < tau.
    * ``GPS+Slice-Loc rerank@K``: the GPS-rejected candidates (``gps_ok`` false in RET.csv, or
      ``gps_dist_m`` beyond an explicit radius) are dropped *before* the selection; a query with
      no candidate left keeps its rank-1 tile and is rejected.

    avg_m: rows with a localization use the estimated camera's error ``loc_err_m``; the
    ``Retrieval`` and ``GPS`` rows (no localization) use the haversine distance from the
    retrieved tile's centre (from its name ``satellite_<lat>_<lon>.png``) to the true camera.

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

Plots: ``nfa_vs_error.png`` (paper Fig. 11), ``theta_hist.png`` (Fig. 8), ``recall.png``; and
``report.md`` with the tables, the plots and the paper's numbers in separate, labelled tables.
"""

from __future__ import annotations

import io
import os
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.formats import float_text

VALIDATION_COLUMNS = ["method", "TP", "FP", "TN", "FN", "PoTN", "RoTN", "F1", "Acc", "R@1", "avg_m"]
RANDOM_COLUMNS = ["split", "PoTN", "RoTN", "F1", "Acc"]
LOC_THRESHOLDS_M = (1, 3, 5, 8, 10)
ORI_THRESHOLDS_DEG = (1, 3, 5, 8, 10)
ACCURACY_COLUMNS = (["method", "filtered", "count", "PoS", "loc_mean_m", "loc_median_m", "ori_mean_deg",
                     "ori_median_deg"] + [f"loc_lt{t}m" for t in LOC_THRESHOLDS_M]
                    + [f"ori_lt{t}deg" for t in ORI_THRESHOLDS_DEG] + ["share_gt10m", "RoTN"])
NEGATIVE_M = 10.0
OUTPUTS = ("validation.csv", "random_validation.csv", "accuracy.csv", "nfa_vs_error.png", "theta_hist.png",
           "recall.png", "report.md")

# SPEC section 7 (and the paper's ablation table): printed beside ours, never as ours.
PAPER_RETRIEVED = [  # method, TP, FP, TN, FN, PoTN, RoTN, Acc, R@1, Avg (m)
    ("Retrieval", 15641, 9838, 0, 0, None, 0.0, 61.38, 61.38, 461.5),
    ("GPS-1km", 15641, 5906, 3932, 0, 100, 39.96, 76.82, 72.59, 61.1),
    ("Slice-Loc", 12698, 2303, 7535, 2943, 71.91, 76.59, 79.41, 84.64, 172.1),
    ("GPS-1km+Slice-Loc", 12698, 1438, 8400, 2943, 74.05, 85.38, 82.80, 89.82, 20.4),
]
PAPER_RANDOM = [("test", 82.81, 90.53, 86.51, 85.88), ("train", 90.42, 90.62, 90.52, 90.61)]
PAPER_ABLATION = [  # stage, loc mean, median, >10m %, ori mean, median, >10deg %, PoR %
    ("CCVPE", 3.36, 1.03, 8.64, 2.73, 1.71, 2.37, 100),
    ("Slice-Loc step 1", 3.18, 1.57, 6.71, 1.53, 0.85, 1.65, 100),
    ("Slice-Loc step 2", 2.31, 0.86, 5.61, 1.57, 0.83, 2.01, 100),
    ("Slice-Loc step 3, lg NFA < 0", 1.07, 0.73, 0.68, 1.14, 0.78, 0.46, 78.18),
    ("Slice-Loc step 3, lg NFA < -1", 0.89, 0.69, 0.24, 1.04, 0.75, 0.18, 66.70),
]


@dataclass
class ReportConf:
    tau: float = 0.0
    tau_strict: float = -1.0  # the "Slice-Loc tau-1" row
    gps_radius_m: float | None = None  # None: the retrieval run's own gating columns


@dataclass
class ReportInputs:
    retrieval: Path
    loc: Path
    gt: Path
    random_loc: list = field(default_factory=list)
    accuracy_loc: Path | None = None  # a positives run for accuracy.csv (default: --loc's positive rows)


# ---------------------------------------------------------------------------------------------
# reading
def _sidecar(path: Path, tail: str) -> Path:
    path = Path(path)
    stem, suf = path.stem, path.suffix or ".csv"
    return path.with_name(stem + tail + (suf if not tail.endswith(".json") else ""))


FAST_MIN_BYTES = 4 << 20  # files this big are parsed by pandas' C reader when they are regular


_NEEDLES = (b", ", b" ,", b",\t", b"\t,", b"\n ", b" \n", b" \r\n", b"\n\t", b"\t\n", b'"')
_BLOCK = 32 << 20


def _regular(path: Path):
    """The header line (text) of ``path`` if the whole file is regular enough for pandas' C
    reader to build the checking reader's table: no NUL, no spaces or tabs to strip around
    fields, no quotes (comma-only lines, which the checking reader skips, the callers find in
    the parsed table). Read in blocks cut at line ends, so memory stays one block."""
    import re

    try:
        fh = open(path, "rb")
    except OSError:
        return None
    with fh:
        head = fh.readline()
        if b"\x00" in head or not head.strip():
            return None
        carry, first, any_rows = b"", True, False
        while True:
            block = fh.read(_BLOCK)
            data = carry + block
            if not block:
                cut = len(data)
            else:
                cut = data.rfind(b"\n") + 1
                if cut == 0:  # one line longer than a block: read on
                    carry = data
                    continue
            part, carry = data[:cut], data[cut:]
            if first and b"\x00" in part[:65536]:
                return None
            first = False
            # most files hold no space, tab or quote: three single-byte searches of the block (fast,
            # unlike two-byte ones) settle it; the others get every check on a copy framed by line
            # ends. Comma-only lines are caught after parsing (rows with every read field empty).
            if b" " in part or b"\t" in part or b'"' in part:
                body = b"\n" + part + (b"" if part.endswith(b"\n") else b"\n")
                if any(n in body for n in _NEEDLES) or re.search(rb"\n,+\r?\n", body):
                    return None
            any_rows = any_rows or bool(part.strip())
            if not block:
                break
    if not any_rows:
        return None
    try:
        return head.decode("utf-8-sig").rstrip("\r\n")
    except UnicodeDecodeError:
        return None


def _fast_frame(path: Path, usecols=None):
    """The DataFrame :func:`read_table` would build, through pandas' C reader: for big regular
    files (:func:`_regular`; every row as wide as the header). None when the file is not that
    regular; the checking reader then takes it (and names any problem), so both give the same
    table."""
    import csv

    import pandas as pd

    head = _regular(path)
    if head is None:
        return None
    try:
        header = next(csv.reader([head]))
        df = pd.read_csv(path, dtype=str, keep_default_na=False, na_filter=False, encoding="utf-8-sig",
                         skip_blank_lines=True, engine="c",
                         usecols=(lambda c: c in usecols) if usecols else None)
    except (ValueError, UnicodeDecodeError, StopIteration, pd.errors.ParserError, pd.errors.EmptyDataError):
        return None
    want = [c for c in header if usecols is None or c in usecols]
    if [c.strip() for c in header] != header or list(df.columns) != want or not isinstance(df.index, pd.RangeIndex):
        return None
    if len(set(header)) != len(header) or not len(df) or df.isna().to_numpy().any():
        return None
    if (df == "").all(axis=1).any():  # a comma-only line (or a row empty where read): checking reader
        return None
    return df


def _floats(col):
    """(float Series, bool Series of cells that are not numbers) of a column of strings; empty
    cells and "nan" are NaN, not errors."""
    import pandas as pd

    vals = pd.to_numeric(col, errors="coerce")
    return vals.astype(float), vals.isna() & ~col.str.lower().isin(["", "nan"])


def read_table(path, kind: str, required=(), numeric=(), optional=False, usecols=None):
    """A CSV as a DataFrame of strings (numeric columns as float); one-line errors naming the file.

    Returns None for a missing ``optional`` file, or one with a header and no rows (a sidecar
    an estimator without that output writes, e.g. ``.single.csv`` without a single-shot pose).
    ``usecols``: keep only these columns (of those present). Big regular files go through
    pandas' C reader (:func:`_fast_frame`), the same table in a fraction of the time and memory.
    """
    import pandas as pd

    from slicecli.formats import read_text_table

    path = Path(path)
    if optional and not path.exists():
        return None
    if path.is_file() and path.stat().st_size >= FAST_MIN_BYTES and not os.environ.get("SLICECLI_REPORT_SLOW"):
        df = _fast_frame(path, usecols=usecols)
        if df is not None and all(c in df.columns for c in required):
            for c in numeric:
                if c in df.columns:
                    vals, bad = _floats(df[c])
                    if bad.any():
                        df = None  # the checking reader names the line
                        break
                    df[c] = vals
            if df is not None:
                df.attrs["path"] = path
                return df
    header, rows, lines, hline = read_text_table(path, kind=kind)
    missing = [c for c in required if c not in header]
    if missing:
        raise SlicecliError(f"missing column(s) {', '.join(missing)} (found {','.join(header)})", path=path,
                            line=hline)
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise SlicecliError(f"duplicate column(s) {', '.join(dup)}", path=path, line=hline)
    if not rows:
        if optional:
            return None
        raise SlicecliError(f"no data rows in {kind}", path=path)
    for rec, line in zip(rows, lines):
        if len(rec) != len(header):
            raise SlicecliError(f"expected {len(header)} fields, got {len(rec)}", path=path, line=line)
    df = pd.DataFrame(rows, columns=header)
    if usecols:
        df = df[[c for c in header if c in usecols]]
    for c in numeric:
        if c not in df.columns:
            continue
        vals, bad = _floats(df[c])
        if bad.any():
            i = int(np.flatnonzero(bad.to_numpy())[0])
            raise SlicecliError(f"column {c} is not a number ({df[c].iloc[i]!r})", path=path, line=lines[i])
        df[c] = vals
    df.attrs["path"] = path
    return df


def _bool(s):
    v = s.astype(str).str.strip().str.lower()
    return v.isin(["true", "1", "yes"]).to_numpy()


def _ids_equal(a, a_path, b, b_path):
    sa, sb = set(a), set(b)
    if sa == sb:
        return
    only_a, only_b = sorted(sa - sb), sorted(sb - sa)
    parts = []
    if only_a:
        parts.append(f"{len(only_a)} only in {a_path} (e.g. {only_a[0]})")
    if only_b:
        parts.append(f"{len(only_b)} only in {b_path} (e.g. {only_b[0]})")
    raise SlicecliError(f"query ids differ between {a_path} and {b_path}: " + "; ".join(parts)
                        + " -- are they from the same split and run?")


def _tile_latlon(names, meta=None):
    """Tile-centre lat/lon of reference ids: from VIGOR names, or (DReSS-D) each tile's tl_pos.txt."""
    meta = meta or {}
    if meta.get("layout") == "dress-d":
        from slicecli.datasets.dress import tile_geo

        base = Path(meta["root"]) / meta["city"] / "sat_img"
        S = int(meta["tile_size"])
        out = []
        for n in names:
            lon, lat = tile_geo(base / Path(n).parent / "tl_pos.txt", S).to_lonlat(S / 2.0, S / 2.0)
            out.append((float(lat), float(lon)))
        out = np.array(out, float).reshape(-1, 2)
        return out[:, 0], out[:, 1]
    from slicecli.datasets.vigor import parse_tile_name

    out = np.array([parse_tile_name(n) for n in names], float).reshape(-1, 2)
    return out[:, 0], out[:, 1]


# ---------------------------------------------------------------------------------------------
# metrics (pure)
def _pct(num, den):
    return 100.0 * num / den if den else math.nan


def f1(p, r):
    if not (np.isfinite(p) and np.isfinite(r)):
        return math.nan
    return 0.0 if p + r == 0 else 2 * p * r / (p + r)


def confusion(right, accepted, err_m=None) -> dict:
    """Reference-validation counts and rates (SPEC 6) for boolean arrays; rates in %."""
    right = np.asarray(right, bool)
    acc = np.asarray(accepted, bool)
    tp = int((right & acc).sum())
    fp = int((~right & acc).sum())
    tn = int((~right & ~acc).sum())
    fn = int((right & ~acc).sum())
    potn, rotn = _pct(tn, tn + fn), _pct(tn, tn + fp)
    out = {"TP": tp, "FP": fp, "TN": tn, "FN": fn, "PoTN": potn, "RoTN": rotn, "F1": f1(potn, rotn),
           "Acc": _pct(tp + tn, len(right)), "R@1": _pct(tp, tp + fp)}
    if err_m is not None:
        e = np.asarray(err_m, float)[acc]
        out["avg_m"] = float(e.mean()) if len(e) else math.nan
    return out


def accuracy_row(method, filtered, loc_err, ori_err, kept, n_all=None) -> dict:
    """One accuracy.csv row: stats of the kept results, RoTN over all (negative = > 10 m)."""
    loc_err = np.asarray(loc_err, float)
    ori_err = np.asarray(ori_err, float)
    kept = np.asarray(kept, bool)
    n_all = len(loc_err) if n_all is None else n_all
    le, oe = loc_err[kept], ori_err[kept]
    cnt = int(kept.sum())

    def stat(f, x):
        return float(f(x)) if len(x) else math.nan

    row = {"method": method, "filtered": "true" if filtered else "false", "count": cnt, "PoS": _pct(cnt, n_all),
           "loc_mean_m": stat(np.mean, le), "loc_median_m": stat(np.median, le),
           "ori_mean_deg": stat(np.mean, oe), "ori_median_deg": stat(np.median, oe)}
    for t in LOC_THRESHOLDS_M:
        row[f"loc_lt{t}m"] = _pct(int((le < t).sum()), cnt)
    for t in ORI_THRESHOLDS_DEG:
        row[f"ori_lt{t}deg"] = _pct(int((oe < t).sum()), cnt)
    row["share_gt10m"] = _pct(int((le > NEGATIVE_M).sum()), cnt)
    neg = loc_err > NEGATIVE_M
    row["RoTN"] = _pct(int((neg & ~kept).sum()), int(neg.sum()))
    return row


def most_confident(score, count):
    """Boolean mask of the ``count`` highest scores (ties: earlier first)."""
    score = np.asarray(score, float)
    order = np.argsort(-np.nan_to_num(score, nan=-np.inf), kind="stable")
    m = np.zeros(len(score), bool)
    m[order[:count]] = True
    return m


# ---------------------------------------------------------------------------------------------
#: The LOC.csv columns the report reads (the others are not loaded: memory at VIGOR scale).
LOC_USED = ("query_id", "ref_id", "rank", "lg_nfa", "loc_err_m", "ori_err_deg", "positive", "gt_x", "gt_y",
            "gt_heading")


@dataclass
class _Data:
    ret: object
    retq: object
    gt: object
    loc: object
    meta: dict
    notes: list


def _load(conf: ReportConf, inputs: ReportInputs) -> _Data:
    ret_p, loc_p, gt_p = Path(inputs.retrieval), Path(inputs.loc), Path(inputs.gt)
    retq_p = _sidecar(ret_p, ".queries")
    notes = []
    ret = read_table(ret_p, "retrieval CSV", required=("query_id", "rank", "ref_id"),
                     numeric=("rank", "score", "gps_dist_m"))
    retq = read_table(retq_p, "retrieval queries CSV", required=("query_id", "positive", "pos_rank"),
                      numeric=("pos_rank", "hit_rank", "top1_gps_dist_m"))
    gt = read_table(gt_p, "ground-truth CSV", required=("query_id", "positive", "lat", "lon"),
                    numeric=("lat", "lon", "gt_x", "gt_y"))
    loc = read_table(loc_p, "localization CSV", required=("query_id", "ref_id", "lg_nfa", "rank", "loc_err_m"),
                     numeric=("lg_nfa", "rank", "loc_err_m", "ori_err_deg", "gt_x", "gt_y", "gt_heading"),
                     usecols=LOC_USED)
    for df, p in ((ret, ret_p), (retq, retq_p), (gt, gt_p)):
        key = ["query_id", "rank"] if df is ret else ["query_id"]
        d = df.duplicated(key)
        if d.any():
            raise SlicecliError(f"duplicate {'/'.join(key)} {df[d].iloc[0][key].tolist()}", path=p)
    dup = loc.duplicated(["query_id", "rank"])
    if dup.any():
        raise SlicecliError(f"query {loc[dup].iloc[0]['query_id']} has two rows of rank "
                            f"{int(loc[dup].iloc[0]['rank'])}", path=loc_p)
    _ids_equal(retq["query_id"], retq_p, gt["query_id"], gt_p)
    _ids_equal(loc["query_id"], loc_p, ret["query_id"], ret_p)
    no_ret = sorted(set(retq["query_id"]) - set(ret["query_id"]))
    if set(ret["query_id"]) - set(retq["query_id"]):
        _ids_equal(ret["query_id"], ret_p, retq["query_id"], retq_p)
    if no_ret:
        notes.append(f"{len(no_ret)} queries have no retrieved tile (GPS restrict) and are left out of "
                     "the validation.")
    pos = dict(zip(gt["query_id"], gt["positive"]))
    bad = retq[retq["positive"] != retq["query_id"].map(pos)]
    if len(bad):
        raise SlicecliError(f"positive tile of query {bad.iloc[0]['query_id']} differs between {retq_p} and {gt_p}")
    # LOC's candidates must be the retrieval's
    m = loc.merge(ret[["query_id", "rank", "ref_id"]], on=["query_id", "rank"], how="left", suffixes=("", "_ret"))
    off = m["ref_id_ret"].isna() | (m["ref_id"] != m["ref_id_ret"])
    if off.any():
        r = m[off].iloc[0]
        raise SlicecliError(f"{loc_p} pair ({r['query_id']}, rank {int(r['rank'])}, {r['ref_id']}) is not in "
                            f"{ret_p} -- localize --retrieval must be run on this retrieval file")
    first = loc.groupby("query_id")["rank"].min()
    if (first != 1).any():
        raise SlicecliError(f"query {first[first != 1].index[0]} has no rank-1 row", path=loc_p)
    loc["right"] = (loc["ref_id"] == loc["query_id"].map(pos)).to_numpy()
    if "positive" in loc.columns:
        disagree = _bool(loc["positive"]) != loc["right"].to_numpy()
        if disagree.any():
            r = loc[disagree].iloc[0]
            raise SlicecliError(f"{loc_p}: 'positive' of ({r['query_id']}, {r['ref_id']}) disagrees with {gt_p}")
    meta_p = _sidecar(loc_p, ".meta.json")
    meta = {}
    if meta_p.exists():
        try:
            meta = json.loads(meta_p.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise SlicecliError(f"cannot read ({exc.__class__.__name__})", path=meta_p) from None
    else:
        notes.append(f"{meta_p.name} not found: no step-1 row (needs meters_per_pixel).")
    return _Data(ret, retq, gt, loc, meta, notes)


def _gps(conf, d: _Data):
    """(top-1 rejected per query id dict, per-(query, rank) ok Series or None, description) or None."""
    import pandas as pd

    retq, ret = d.retq, d.ret
    top1 = None
    how = None
    if conf.gps_radius_m is not None:
        if "top1_gps_dist_m" in retq.columns:
            top1 = dict(zip(retq["query_id"], ~(retq["top1_gps_dist_m"] <= conf.gps_radius_m)))
        elif "gps_dist_m" in ret.columns:
            r1 = ret[ret["rank"] == 1]
            top1 = dict(zip(r1["query_id"], ~(r1["gps_dist_m"] <= conf.gps_radius_m)))
        how = f"rank-1 tile farther than {conf.gps_radius_m:g} m from the GPS fix"
    elif "gps_rejected" in retq.columns:
        top1 = dict(zip(retq["query_id"], _bool(retq["gps_rejected"])))
        how = "the retrieval run's gps_rejected flag"
    elif "gps_ok" in ret.columns:
        r1 = ret[ret["rank"] == 1]
        top1 = dict(zip(r1["query_id"], ~_bool(r1["gps_ok"])))
        how = "the retrieval run's gps_ok flag of the rank-1 tile"
    if top1 is None:
        return None
    per = None
    index = pd.MultiIndex.from_arrays([ret["query_id"], ret["rank"].astype(int)]) if len(ret) else None
    if conf.gps_radius_m is not None and "gps_dist_m" in ret.columns:
        per = pd.Series((ret["gps_dist_m"] <= conf.gps_radius_m).to_numpy(bool), index=index)
    elif "gps_ok" in ret.columns:
        per = pd.Series(np.asarray(_bool(ret["gps_ok"]), bool), index=index)
    return top1, per, how


def validation(conf: ReportConf, d: _Data):
    """Rows of validation.csv (list of dicts) and notes."""
    from slicecli.geo import haversine_m
    from slicecli.rerank import select

    import pandas as pd

    notes = []
    loc = d.loc
    gt = d.gt.set_index("query_id")
    top = loc[loc["rank"] == 1].copy()
    qids = top["query_id"].to_numpy()
    tlat, tlon = _tile_latlon(top["ref_id"], d.meta)
    tile_err = haversine_m(tlat, tlon, gt.loc[qids, "lat"].to_numpy(), gt.loc[qids, "lon"].to_numpy())
    right = top["right"].to_numpy()
    sl_acc = top["lg_nfa"].to_numpy() < conf.tau
    rows = [{"method": "Retrieval", **confusion(right, np.ones(len(top), bool), tile_err)}]
    gps = _gps(conf, d)
    if gps is None:
        notes.append("No GPS information in the retrieval files: GPS rows omitted "
                     "(retrieve with --gps or --gps-noise-m to get them).")
    else:
        top1_rej, per, how = gps
        g_ok = ~pd.Series(top1_rej, dtype=bool).reindex(qids, fill_value=True).to_numpy(bool)
        notes.append(f"GPS rejection: {how}.")
        rows.append({"method": "GPS", **confusion(right, g_ok, tile_err)})
    rows.append({"method": "Slice-Loc", **confusion(right, sl_acc, top["loc_err_m"])})
    if gps is not None:
        rows.append({"method": "GPS+Slice-Loc", **confusion(right, sl_acc & g_ok, top["loc_err_m"])})
    K = int(loc["rank"].max())
    if K > 1:
        sel = select(loc, topk=None, rerank=True, tau=conf.tau)
        rows.append({"method": f"Slice-Loc rerank@{K}",
                     **confusion(sel["right"], sel["lg_nfa"].to_numpy() < conf.tau, sel["loc_err_m"])})
        if gps is not None:
            if per is None:
                notes.append("No per-candidate GPS flag (gps_ok / gps_dist_m in the retrieval CSV): "
                             "GPS+Slice-Loc rerank row omitted.")
            else:
                ok = per.reindex(pd.MultiIndex.from_arrays([loc["query_id"], loc["rank"].astype(int)]),
                                 fill_value=False).to_numpy(bool)
                cand = loc[ok]
                s2 = select(cand, topk=None, rerank=True, tau=conf.tau) if len(cand) else cand.iloc[:0]
                s2 = s2.set_index("query_id")
                has = pd.Index(qids).isin(s2.index)
                s2 = s2.reindex(qids)
                # every candidate GPS-rejected: the rank-1 tile, rejected
                pr = np.where(has, s2["right"].to_numpy(object), top["right"].to_numpy(object)).astype(bool)
                pe = np.where(has, s2["loc_err_m"].to_numpy(float), top["loc_err_m"].to_numpy(float))
                accepted = has & (np.where(has, s2["lg_nfa"].to_numpy(float), np.inf) < conf.tau)
                rows.append({"method": f"GPS+Slice-Loc rerank@{K}", **confusion(pr, accepted, pe)})
    return rows, notes


def random_validation(conf: ReportConf, paths) -> list:
    rows = []
    for p in paths:
        p = Path(p)
        loc = read_table(p, "random-reference localization CSV", required=("query_id", "ref_id", "lg_nfa", "positive"),
                         numeric=("lg_nfa", "rank"), usecols=("query_id", "ref_id", "lg_nfa", "positive", "rank"))
        if "rank" in loc.columns:
            loc = loc[loc["rank"] == 1]
        name = p.stem
        meta_p = _sidecar(p, ".meta.json")
        if meta_p.exists():
            try:
                sp = json.loads(meta_p.read_text(encoding="utf-8")).get("split")
                if sp:
                    name = Path(str(sp)).stem if ("/" in str(sp) or str(sp).endswith(".txt")) else str(sp)
            except (OSError, ValueError):
                pass
        c = confusion(_bool(loc["positive"]), loc["lg_nfa"].to_numpy() < conf.tau)
        rows.append({"split": name, **{k: c[k] for k in ("PoTN", "RoTN", "F1", "Acc")},
                     "_counts": (c["TP"], c["FP"], c["TN"], c["FN"])})
    return rows


def _pair_keys(q, r) -> np.ndarray:
    """One string per (query_id, ref_id) pair (ids cannot hold the unit separator)."""
    return (np.asarray(q, dtype=object) + "\x1f" + np.asarray(r, dtype=object)).astype(object)


STEP1_CHUNK = 8192  # pairs per l1_camera call: ~50 MB per (pairs, 66, 12) float64 temporary


def _step1(pop, poses, mpp):
    """(loc_err_m, ori_err_deg) of the no-outlier-removal camera for the population's pairs.

    Vectorised: the poses' rows are sorted once by (pair, slice); each pair's rows are then a
    contiguous run, gathered per slice count n as one (pairs, n) index array."""
    import pandas as pd

    from slicecli.osa import l1_camera, mean_heading

    pk = _pair_keys(poses["query_id"].to_numpy(), poses["ref_id"].to_numpy())
    codes, uniq = pd.factorize(pk, sort=False)
    sl = poses["slice"].astype(int).to_numpy()
    order = np.lexsort((sl, codes))
    counts = np.bincount(codes, minlength=len(uniq))
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    want = pd.Index(uniq).get_indexer(_pair_keys(pop["query_id"].to_numpy(), pop["ref_id"].to_numpy()))
    if (want < 0).any():
        i = int(np.flatnonzero(want < 0)[0])
        return None, f"LOC.poses.csv lacks pair {(pop['query_id'].iloc[i], pop['ref_id'].iloc[i])}: no step-1 row."
    x, y, hd_all = (poses[c].to_numpy(float)[order] for c in ("x", "y", "heading"))
    le = np.full(len(pop), np.nan)
    oe = np.full(len(pop), np.nan)
    gx, gy, gh = (pop[c].to_numpy(float) for c in ("gt_x", "gt_y", "gt_heading"))
    n_of = counts[want]
    blocks = [(n, idx[a:a + STEP1_CHUNK]) for n in np.unique(n_of) for idx in [np.flatnonzero(n_of == n)]
              for a in range(0, len(idx), STEP1_CHUNK)]
    for n, idx in blocks:  # rows are independent: chunks bound the (pairs, candidates, n) temporaries
        rows = start[want[idx]][:, None] + np.arange(n)[None, :]
        xy = np.stack([x[rows], y[rows]], axis=-1)
        hd = hd_all[rows]
        cam = l1_camera(xy, hd)
        h = mean_heading(hd)
        le[idx] = np.hypot(cam[:, 0] - gx[idx], cam[:, 1] - gy[idx]) * mpp
        d = np.abs(h - gh[idx]) % 360.0
        oe[idx] = np.minimum(d, 360.0 - d)
    return (le, oe), None


def accuracy(conf: ReportConf, d: _Data, inputs: ReportInputs):
    notes = []
    if inputs.accuracy_loc is not None:
        ap = Path(inputs.accuracy_loc)
        aloc = read_table(ap, "localization CSV", required=("query_id", "ref_id", "lg_nfa", "loc_err_m"),
                          numeric=("lg_nfa", "rank", "loc_err_m", "ori_err_deg", "gt_x", "gt_y", "gt_heading"),
                          usecols=LOC_USED)
        unknown = sorted(set(aloc["query_id"]) - set(d.gt["query_id"]))
        if unknown:
            raise SlicecliError(f"{len(unknown)} query ids of {ap} are not in {inputs.gt} (e.g. {unknown[0]})")
        pos = dict(zip(d.gt["query_id"], d.gt["positive"]))
        aloc["right"] = (aloc["ref_id"] == aloc["query_id"].map(pos)).to_numpy()
        meta_p = _sidecar(ap, ".meta.json")
        meta = json.loads(meta_p.read_text(encoding="utf-8")) if meta_p.exists() else {}
        src = ap
    else:
        aloc, meta, src = d.loc, d.meta, Path(inputs.loc)
    pop = aloc[aloc["right"]].drop_duplicates(["query_id", "ref_id"]).reset_index(drop=True)
    n_q = d.gt["query_id"].nunique()
    notes.append(f"Accuracy: {len(pop)} of {n_q} queries have their positive tile among the localized pairs of "
                 f"{src.name} (all its rows whose reference is the positive, any rank).")
    for c in ("ori_err_deg",):
        if c not in pop.columns:
            raise SlicecliError(f"missing column {c}", path=src)
    le, oe = pop["loc_err_m"].to_numpy(float), pop["ori_err_deg"].to_numpy(float)
    lg = pop["lg_nfa"].to_numpy(float)
    N = len(pop)
    acc = lg < conf.tau
    allk = np.ones(N, bool)
    rows = [accuracy_row("Slice-Loc", False, le, oe, allk), accuracy_row("Slice-Loc", True, le, oe, acc)]
    single = read_table(_sidecar(src, ".single"), "single-shot CSV", required=("query_id", "ref_id", "score",
                        "loc_err_m", "ori_err_deg"), numeric=("score", "loc_err_m", "ori_err_deg"), optional=True,
                        usecols=("query_id", "ref_id", "score", "loc_err_m", "ori_err_deg"))
    if single is None:
        notes.append(f"{_sidecar(src, '.single').name} not found: no single-shot rows.")
    else:
        s = pop[["query_id", "ref_id"]].merge(single, on=["query_id", "ref_id"], how="left")
        if s["score"].isna().all() and s["loc_err_m"].isna().all():
            notes.append("LOC.single.csv has none of the positive pairs: no single-shot rows.")
        elif s["loc_err_m"].isna().any():
            notes.append("LOC.single.csv lacks some positive pairs: no single-shot rows.")
        else:
            sle, soe = s["loc_err_m"].to_numpy(float), s["ori_err_deg"].to_numpy(float)
            rows.append(accuracy_row("single-shot", False, sle, soe, allk))
            rows.append(accuracy_row("single-shot", True, sle, soe, most_confident(s["score"], int(acc.sum()))))
    rows.append(accuracy_row(f"Slice-Loc tau{conf.tau_strict:g}", True, le, oe, lg < conf.tau_strict))
    poses = read_table(_sidecar(src, ".poses"), "slice-pose CSV", required=("query_id", "slice", "x", "y", "heading",
                       "ref_id"), numeric=("x", "y", "heading"), optional=True,
                       usecols=("query_id", "slice", "x", "y", "heading", "ref_id"))
    mpp = meta.get("meters_per_pixel")
    if poses is None:
        notes.append(f"{_sidecar(src, '.poses').name} not found: no step-1 row.")
    elif mpp is None or not {"gt_x", "gt_y", "gt_heading"} <= set(pop.columns):
        notes.append("no meters_per_pixel (LOC.meta.json) or gt_x/gt_y/gt_heading in LOC.csv: no step-1 row.")
    elif N:
        res, why = _step1(pop, poses, float(mpp))
        if res is None:
            notes.append(why)
        else:
            rows.append(accuracy_row("Slice-Loc step1", False, res[0], res[1], allk))
    rows.append(accuracy_row("Slice-Loc step2", False, le, oe, allk))
    return rows, pop, notes


# ---------------------------------------------------------------------------------------------
# plots (Agg canvas, no pyplot state)
def _fig(w=7.0, h=4.0, ncols=1):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=110)
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]
    return fig, axes


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def plot_nfa_vs_error(loc, pop, conf) -> bytes:
    fig, (a, b) = _fig(11, 4.2, 2)
    lg = loc["lg_nfa"].to_numpy(float)
    fin = np.isfinite(lg)
    top = (np.nanmax(lg[fin]) if fin.any() else 0.0) + 1.0
    shown = np.where(fin, lg, top)
    err = np.maximum(loc["loc_err_m"].to_numpy(float), 1e-2)
    right = loc["right"].to_numpy(bool)
    a.scatter(err[right], shown[right], s=12, c="tab:blue", label="positive reference")
    a.scatter(err[~right], shown[~right], s=12, c="tab:red", marker="x", label="wrong reference")
    if (~fin).any():
        a.axhline(top, color="grey", lw=0.5, ls=":")
        a.text(err.min(), top, " lg NFA = inf", va="bottom", fontsize=7, color="grey")
    a.axhline(conf.tau, color="k", lw=0.8, ls="--", label=f"tau = {conf.tau:g}")
    a.axhline(conf.tau_strict, color="k", lw=0.8, ls=":", label=f"tau = {conf.tau_strict:g}")
    a.set_xscale("log")
    a.set_xlabel("localization error (m)")
    a.set_ylabel("lg NFA")
    a.set_title("(a) lg NFA vs localization error")
    a.legend(fontsize=7)
    # (b) share of rejected results per 2-m error bin, positive references (the localization study)
    e = pop["loc_err_m"].to_numpy(float)
    pl = pop["lg_nfa"].to_numpy(float)
    edges = np.arange(0, 22, 2.0)
    labels = [f"{int(lo)}-{int(hi)}" for lo, hi in zip(edges[:-1], edges[1:])] + [">20"]
    idx = np.minimum(np.searchsorted(edges, e, side="right") - 1, len(labels) - 1)
    x = np.arange(len(labels))
    for off, t, col in ((-0.2, conf.tau, "tab:orange"), (0.2, conf.tau_strict, "tab:purple")):
        share = [100.0 * np.mean(pl[idx == i] >= t) if (idx == i).any() else 0.0 for i in range(len(labels))]
        b.bar(x + off, share, width=0.4, color=col, label=f"lg NFA >= {t:g}")
    counts = [int((idx == i).sum()) for i in range(len(labels))]
    for xi, c in zip(x, counts):
        b.text(xi, 101, str(c), ha="center", fontsize=6, color="grey")
    b.set_xticks(x)
    b.set_xticklabels(labels, rotation=45, fontsize=7)
    b.set_ylim(0, 108)
    b.set_xlabel("localization error bin (m), positive references; grey: count")
    b.set_ylabel("rejected (%)")
    b.set_title("(b) share of rejected results per 2-m bin")
    b.legend(fontsize=7)
    return _png(fig)


def _used_null(meta):
    from slicecli.nullmodel import BackgroundModel

    p = ((meta or {}).get("settings") or {}).get("null")
    if p:
        try:
            return BackgroundModel.load(p), f"Q used ({Path(p).name})"
        except SlicecliError:
            return BackgroundModel.default(), f"Q default (could not read {p})"
    return BackgroundModel.default(), "Q used (SPEC 4 reference)"


SLICES_CHUNK_ROWS = 500_000
SLICES_USED = ("query_id", "ref_id", "theta", "inlier")


def _theta_parts(df, wrong_keys):
    """(theta, inlier flags, wrong-reference pair codes, their thetas) of a slices table (part);
    id and flag columns may be categorical (the chunked reader's): then each distinct value or
    pair is looked at once, not once per row."""
    import pandas as pd

    th = df["theta"].to_numpy(float)
    if "inlier" not in df.columns:
        inl = np.zeros(len(th), bool)
    elif isinstance(df["inlier"].dtype, pd.CategoricalDtype):
        inl = _bool(pd.Series(df["inlier"].cat.categories.astype(str)))[df["inlier"].cat.codes.to_numpy()]
    else:
        inl = _bool(df["inlier"])
    if "ref_id" not in df.columns or not len(wrong_keys):
        return th, inl, np.zeros(0, np.int32), np.zeros(0)
    q, r = df["query_id"], df["ref_id"]
    if isinstance(q.dtype, pd.CategoricalDtype) and isinstance(r.dtype, pd.CategoricalDtype):
        nr = len(r.cat.categories)
        pair = q.cat.codes.to_numpy(np.int64) * nr + r.cat.codes.to_numpy(np.int64)
        uniq, inv = np.unique(pair, return_inverse=True)
        qs = np.asarray(q.cat.categories.astype(str), dtype=object)[uniq // nr]
        rs = np.asarray(r.cat.categories.astype(str), dtype=object)[uniq % nr]
        code = wrong_keys.get_indexer(_pair_keys(qs, rs))[inv.ravel()]
    else:
        code = wrong_keys.get_indexer(_pair_keys(q.to_numpy(), r.to_numpy()))
    w = code >= 0
    return th, inl, code[w].astype(np.int32), th[w]


def slice_thetas(path, loc):
    """What the theta histogram needs of ``LOC.slices.csv``: (theta (S,) deg, inlier (S,) bool,
    wrong-reference thetas without each pair's two smallest) or None without the file.

    Big regular files are read in chunks of :data:`SLICES_CHUNK_ROWS` rows through pandas' C
    reader, keeping only these numbers (the ids of millions of rows would not fit in memory as
    strings); others, or a chunk that does not parse, go through :func:`read_table`, which names
    the bad line. Both give the same arrays."""
    import pandas as pd

    from slicecli.calibrate import drop_two_smallest

    path = Path(path)
    if not path.exists():
        return None
    wrong = loc[~loc["right"]]
    wrong_keys = pd.Index(_pair_keys(wrong["query_id"].to_numpy(), wrong["ref_id"].to_numpy())).unique()
    parts = None
    head = None
    if path.stat().st_size >= FAST_MIN_BYTES and not os.environ.get("SLICECLI_REPORT_SLOW"):
        head = _regular(path)
    if head is not None:
        import csv

        header = next(csv.reader([head]))
        cols = [c for c in header if c in SLICES_USED]
        if "query_id" in cols and "theta" in cols and len(set(header)) == len(header):
            parts = []
            try:
                dt = {c: ("category" if c != "theta" else str) for c in cols}
                reader = pd.read_csv(path, dtype=dt, keep_default_na=False, na_filter=False, encoding="utf-8-sig",
                                     skip_blank_lines=True, engine="c", usecols=cols, chunksize=SLICES_CHUNK_ROWS)
                for df in reader:
                    if list(df.columns) != cols or df["theta"].isna().any() or \
                            any((df[c].cat.codes < 0).any() for c in cols if c != "theta") or \
                            "" in df["query_id"].cat.categories:
                        parts = None  # a short row, a comma-only line: the checking reader's job
                        break
                    vals, bad = _floats(df["theta"])
                    if bad.any():
                        parts = None  # the checking reader names the line
                        break
                    df["theta"] = vals
                    parts.append(_theta_parts(df, wrong_keys))
            except (ValueError, UnicodeDecodeError, pd.errors.ParserError, pd.errors.EmptyDataError):
                parts = None
            if parts is not None and not parts:
                parts = None
    if parts is None:
        slices = read_table(path, "slices CSV", required=("query_id", "theta"), numeric=("theta",), optional=True,
                            usecols=SLICES_USED)
        if slices is None:
            return np.zeros(0), np.zeros(0, bool), np.zeros(0)
        parts = [_theta_parts(slices, wrong_keys)]
    th = np.concatenate([p[0] for p in parts])
    inl = np.concatenate([p[1] for p in parts])
    code_w = np.concatenate([p[2] for p in parts])
    th_w = np.concatenate([p[3] for p in parts])
    tw = drop_two_smallest(code_w, th_w)
    return th, inl, tw


def plot_theta_hist(thetas, meta) -> tuple:
    """(png bytes, note). Stacked inlier/outlier histogram of all slices, the wrong references'
    thetas as a step line, the used Q density and a fit to the wrong-reference thetas.
    ``thetas``: :func:`slice_thetas`'s arrays (None: no slices file)."""
    from slicecli.calibrate import fit

    fig, (a,) = _fig(7, 4.2)
    note = None
    edges = np.arange(0, 182, 2.0)
    if thetas is None or not len(thetas[0]):
        a.text(0.5, 0.5, "no LOC.slices.csv", ha="center", transform=a.transAxes)
        return _png(fig), "LOC.slices.csv not found: empty theta histogram."
    th, inl, tw = thetas
    w = np.full(len(th), 1.0 / (len(th) * 2.0))
    heights = np.histogram(th, bins=edges)[0] / (len(th) * 2.0)
    a.hist([th[inl], th[~inl]], bins=edges, weights=[w[inl], w[~inl]], stacked=True,
           color=["tab:green", "tab:gray"], label=["inliers (all pairs)", "outliers (all pairs)"])
    if len(tw):
        a.hist(tw, bins=edges, density=True, histtype="step", color="tab:red", lw=1.2,
               label=f"wrong references ({len(tw)} slices, 2 per pair dropped)")
    t = np.linspace(0, 180, 721)
    used, label = _used_null(meta)
    a.plot(t, used.pdf(t), color="k", lw=1.5, label=label)
    if len(tw) >= 100:
        try:
            f = fit(tw)
            a.plot(t, f.model.pdf(t), color="tab:red", ls="--", lw=1.2,
                   label=f"fit to wrong refs (x1={f.model.x1:.1f}, x0={f.model.x0:.1f}; KS {f.ks:.3f}; used Q: KS {_ks(tw, used):.3f})")
        except SlicecliError as exc:
            note = f"theta fit skipped: {exc}"
    else:
        note = f"only {len(tw)} wrong-reference slice errors: no fitted Q in theta_hist.png."
    top = 1.4 * max(float(heights[1:].max()) if len(heights) > 1 else 0.0, float(used.pdf(t).max()))
    if heights.max() > top:  # the near-zero errors of the camera-defining slices: clip, say so
        a.set_ylim(0, top)
        a.text(1, top * 0.97, f"first bin {heights[0]:.3f} (clipped)", fontsize=7, va="top")
    a.set_xlabel("theta (deg)")
    a.set_ylabel("density (1/deg)")
    a.set_xlim(0, 180)
    a.set_title("Slice geometric error theta at the final camera")
    a.legend(fontsize=7)
    return _png(fig), note


def _ks(t, model):
    from slicecli.calibrate import ks_distance

    return ks_distance(t, model)


def plot_recall(retq, n_tiles=None) -> bytes:
    fig, (a,) = _fig(6, 4)
    r = retq["pos_rank"].to_numpy(float)
    kmax = int(max(n_tiles or 0, np.nanmax(r) + 1 if len(r) else 1))
    k = np.arange(1, kmax + 1)
    rec = 100.0 * (r[None, :] < k[:, None]).mean(axis=1)
    a.plot(k, rec, color="tab:blue")
    for kk in (1, 5, 10):
        if kk <= kmax:
            a.plot(kk, rec[kk - 1], "o", color="tab:blue")
            a.annotate(f"R@{kk} {rec[kk - 1]:.1f}", (kk, rec[kk - 1]), textcoords="offset points", xytext=(4, -10),
                       fontsize=7)
    a.set_xscale("log")
    a.set_xlabel("k")
    a.set_ylabel("recall@k (%)")
    a.set_ylim(0, 102)
    a.set_title(f"Retrieval recall@k ({len(r)} queries)")
    a.grid(alpha=0.3)
    return _png(fig)


# ---------------------------------------------------------------------------------------------
# writing
def _csv_text(rows, cols) -> str:
    import csv

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        out = []
        for c in cols:
            v = r.get(c)
            if isinstance(v, float):
                out.append("" if not math.isfinite(v) else float_text(v))
            else:
                out.append("" if v is None else str(v))
        w.writerow(out)
    return buf.getvalue()


def _md_val(v, digits=2):
    if v is None:
        return "-"
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, float):
        return "-" if not math.isfinite(v) else f"{v:.{digits}f}"
    return str(v)


def _md_table(rows, cols, headers=None) -> str:
    headers = headers or cols
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    for r in rows:
        vals = r if isinstance(r, (list, tuple)) else [r.get(c) for c in cols]
        lines.append("| " + " | ".join(_md_val(v) for v in vals) + " |")
    return "\n".join(lines)


def _markdown(conf, inputs, val, rand, accu, notes, meta, retmetrics, out_dir=None) -> str:
    import os

    def rel(p):  # relative to the report's folder: a moved or copied study still reads right
        return os.path.relpath(p, out_dir) if out_dir is not None else str(p)

    md = ["# slicecli report", ""]
    md.append(f"Inputs (paths relative to this report's folder): retrieval `{rel(inputs.retrieval)}`, "
              f"localization `{rel(inputs.loc)}`, truth `{rel(inputs.gt)}`"
              + (f", random references {', '.join(f'`{rel(p)}`' for p in inputs.random_loc)}" if inputs.random_loc else "")
              + (f", accuracy run `{rel(inputs.accuracy_loc)}`" if inputs.accuracy_loc else "") + ".")
    if meta:
        s = meta.get("settings", {})
        md.append(f"Dataset `{meta.get('city')}` / `{meta.get('split')}`, estimator `{s.get('estimator')}`, "
                  f"n = {s.get('slices')} slices, {meta.get('meters_per_pixel')} m/px; tau = {conf.tau:g}.")
    if retmetrics:
        md.append("Retrieval: " + ", ".join(f"{k} {retmetrics[k]:.2f}" for k in ("R@1", "R@5", "R@10", "R@1%", "hit_rate")
                                            if isinstance(retmetrics.get(k), (int, float))) + " (%).")
    md += ["", "## Retrieved-reference validation (ours)", "",
           "Positive = the selected reference is the query's positive tile. Rates in %; `-` = undefined (0/0). "
           "Avg (m): estimated camera's error for Slice-Loc rows, tile-centre distance for Retrieval/GPS.", "",
           _md_table(val, VALIDATION_COLUMNS, ["method", "TP", "FP", "TN", "FN", "PoTN", "RoTN", "F1", "Acc", "R@1",
                                               "Avg (m)"]), "",
           "### Paper (VIGOR Chicago, Sample4Geo top-1) — not our results", "",
           _md_table(PAPER_RETRIEVED, None, ["method", "TP", "FP", "TN", "FN", "PoTN", "RoTN", "Acc", "R@1",
                                            "Avg (m)"]), ""]
    md += ["## Random-reference validation (ours)", ""]
    if rand:
        md += [_md_table([[r["split"], *r["_counts"], r["PoTN"], r["RoTN"], r["F1"], r["Acc"]] for r in rand], None,
                         ["split", "TP", "FP", "TN", "FN", "PoTN", "RoTN", "F1", "Acc"]), ""]
    else:
        md += ["Not run (give `--random-loc LOC.csv` from `make-pairs --mode random` -> `localize --pairs`).", ""]
    md += ["### Paper (DReSS same-area, random references) — not our results", "",
           _md_table(PAPER_RANDOM, None, RANDOM_COLUMNS), ""]
    md += ["## Localization accuracy on the positive references (ours)", "",
           "Errors over the kept results; PoS = kept / all (%); shares in %; RoTN: negative = error > 10 m.", "",
           _md_table(accu, ["method", "filtered", "count", "PoS", "loc_mean_m", "loc_median_m", "share_gt10m",
                            "ori_mean_deg", "ori_median_deg", "loc_lt1m", "loc_lt5m", "loc_lt10m", "ori_lt5deg",
                            "RoTN"],
                     ["method", "filtered", "count", "PoS", "loc mean (m)", "loc median (m)", ">10 m (%)",
                      "ori mean (deg)", "ori median (deg)", "<1 m", "<5 m", "<10 m", "<5 deg", "RoTN"]), "",
           "### Paper (DReSS same-area test, 45 deg noise, ablation table) — not our results", "",
           _md_table(PAPER_ABLATION, None, ["stage", "loc mean (m)", "loc median (m)", ">10 m (%)", "ori mean (deg)",
                                           "ori median (deg)", ">10 deg (%)", "PoR (%)"]), ""]
    md += ["## Plots", "", "![lg NFA vs localization error](nfa_vs_error.png)", "",
           "![theta histogram](theta_hist.png)", "", "![recall@k](recall.png)", ""]
    if notes:
        md += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    return "\n".join(md)


def main(conf: ReportConf, inputs: ReportInputs, out_dir) -> Path:
    """Compute everything in memory, then write all outputs of ``out_dir`` in one atomic group."""
    from slicecli.atomic import atomic_group

    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise SlicecliError("report output exists and is not a directory", path=out_dir)
    d = _load(conf, inputs)
    notes = list(d.notes)
    val, n1 = validation(conf, d)
    rand = random_validation(conf, inputs.random_loc)
    accu, pop, n2 = accuracy(conf, d, inputs)
    notes += n1 + n2
    thetas = slice_thetas(_sidecar(inputs.loc, ".slices"), d.loc)
    retm_p = _sidecar(inputs.retrieval, ".metrics.json")
    retm = {}
    if retm_p.exists():
        try:
            retm = json.loads(retm_p.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            notes.append(f"{retm_p.name} unreadable: retrieval metrics not shown.")
    png_nfa = plot_nfa_vs_error(d.loc, pop, conf)
    png_theta, n3 = plot_theta_hist(thetas, d.meta)
    if n3:
        notes.append(n3)
    png_rec = plot_recall(d.retq, retm.get("tiles"))
    md = _markdown(conf, inputs, val, rand, accu, notes, d.meta, retm, out_dir)
    files = {"validation.csv": _csv_text(val, VALIDATION_COLUMNS).encode(),
             "accuracy.csv": _csv_text(accu, ACCURACY_COLUMNS).encode(),
             "nfa_vs_error.png": png_nfa, "theta_hist.png": png_theta, "recall.png": png_rec,
             "report.md": md.encode("utf-8")}
    if rand:
        files["random_validation.csv"] = _csv_text(rand, RANDOM_COLUMNS).encode()
    out_dir.mkdir(parents=True, exist_ok=True)
    names = list(files)
    with atomic_group([out_dir / n for n in names]) as tmps:
        for n, t in zip(names, tmps):
            Path(t).write_bytes(files[n])
    return out_dir
