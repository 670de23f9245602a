"""The report's CSV readers and writer.

:func:`read_table` is the checking reader (one-line errors naming the file and line); big
regular files take pandas' C reader (:func:`fast_frame`) and give the same table.
:func:`slice_thetas` reads ``LOC.slices.csv`` in chunks of :data:`SLICES_CHUNK_ROWS` rows.
:func:`csv_text` writes the report's tables (floats as :func:`slicecli.formats.float_text`,
NaN as an empty cell).
"""

from __future__ import annotations

import io
import math
import os
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.formats import float_text


def sidecar(path: Path, tail: str) -> Path:
    """The file written beside ``path``: ``sidecar("a/LOC.csv", ".poses")`` is ``a/LOC.poses.csv``,
    ``sidecar("a/LOC.csv", ".meta.json")`` is ``a/LOC.meta.json``."""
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


def fast_frame(path: Path, usecols=None):
    """The DataFrame :func:`read_table` would build, through pandas' C reader: for big regular
    files (no NUL, no spaces to strip, no quotes; every row as wide as the header). None when the
    file is not that regular; the checking reader then takes it (and names any problem), so both
    give the same table."""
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
    pandas' C reader (:func:`fast_frame`), the same table in a fraction of the time and memory.
    """
    import pandas as pd

    from slicecli.formats import read_text_table

    path = Path(path)
    if optional and not path.exists():
        return None
    if path.is_file() and path.stat().st_size >= FAST_MIN_BYTES and not os.environ.get("SLICECLI_REPORT_SLOW"):
        df = fast_frame(path, usecols=usecols)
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


def flags(s):
    """A Series of flag texts as a numpy bool array: "true", "1", "yes" (any case, spaces around)
    are true, anything else false."""
    v = s.astype(str).str.strip().str.lower()
    return v.isin(["true", "1", "yes"]).to_numpy()


def pair_keys(q, r) -> np.ndarray:
    """One string per (query_id, ref_id) pair (ids cannot hold the unit separator)."""
    return (np.asarray(q, dtype=object) + "\x1f" + np.asarray(r, dtype=object)).astype(object)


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
        inl = flags(pd.Series(df["inlier"].cat.categories.astype(str)))[df["inlier"].cat.codes.to_numpy()]
    else:
        inl = flags(df["inlier"])
    if "ref_id" not in df.columns or not len(wrong_keys):
        return th, inl, np.zeros(0, np.int32), np.zeros(0)
    q, r = df["query_id"], df["ref_id"]
    if isinstance(q.dtype, pd.CategoricalDtype) and isinstance(r.dtype, pd.CategoricalDtype):
        nr = len(r.cat.categories)
        pair = q.cat.codes.to_numpy(np.int64) * nr + r.cat.codes.to_numpy(np.int64)
        uniq, inv = np.unique(pair, return_inverse=True)
        qs = np.asarray(q.cat.categories.astype(str), dtype=object)[uniq // nr]
        rs = np.asarray(r.cat.categories.astype(str), dtype=object)[uniq % nr]
        code = wrong_keys.get_indexer(pair_keys(qs, rs))[inv.ravel()]
    else:
        code = wrong_keys.get_indexer(pair_keys(q.to_numpy(), r.to_numpy()))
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

    from slicecli.nullmodel import drop_two_smallest

    path = Path(path)
    if not path.exists():
        return None
    wrong = loc[~loc["right"]]
    wrong_keys = pd.Index(pair_keys(wrong["query_id"].to_numpy(), wrong["ref_id"].to_numpy())).unique()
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


def csv_text(rows, cols) -> str:
    """The CSV text of ``rows`` (dicts) in columns ``cols``: floats as
    :func:`slicecli.formats.float_text`, NaN/inf and None as empty cells."""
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


def sidecar_evidence(loc_csv):
    """The estimator's own evidence per (query_id, ref_id) from a run's sidecars
    (:data:`slicecli.rerank.features.EVIDENCE_COLUMNS`): the single shot's lat/lon and score
    (LOC.single.csv), the mean per-slice score and the lg NFA of the slices' own points
    (:func:`slicecli.rerank.features.raw_lg_nfa`, LOC.poses.csv); NaN columns where a sidecar or a column is missing or
    empty (an estimator without that output)."""
    import pandas as pd

    from slicecli.rerank.features import EVIDENCE_COLUMNS, raw_lg_nfa, slice_score_mean

    loc_csv = Path(loc_csv)
    key = ["query_id", "ref_id"]
    out = pd.DataFrame(columns=key + list(EVIDENCE_COLUMNS))
    single = read_table(loc_csv.with_name(loc_csv.stem + ".single.csv"), "single-shot CSV", optional=True,
                        required=("query_id", "ref_id", "score", "lat", "lon"), numeric=("score", "lat", "lon"),
                        usecols=("query_id", "ref_id", "score", "lat", "lon"))
    if single is not None:
        out = single.rename(columns={"lat": "single_lat", "lon": "single_lon", "score": "single_score"})
    raw_cols = ("raw_x", "raw_y", "heading")
    poses = read_table(loc_csv.with_name(loc_csv.stem + ".poses.csv"), "slice-pose CSV", optional=True,
                       required=("query_id", "ref_id", "slice", "score"), numeric=("slice", "score") + raw_cols,
                       usecols=("query_id", "ref_id", "slice", "score") + raw_cols)
    if poses is not None:
        # one row per (query, ref) pair that exists: unstack keeps the observed pairs only (a
        # pivot_table with dropna=False spans every query x every tile, ~1e9 rows at VIGOR scale)
        try:
            wide = poses.set_index([*key, "slice"])["score"].unstack("slice")
        except ValueError:
            raise SlicecliError("a (query_id, ref_id, slice) appears twice",
                                path=loc_csv.with_name(loc_csv.stem + ".poses.csv")) from None
        ev = {"slice_score_mean": slice_score_mean(wide.to_numpy(float))}
        if all(c in poses.columns for c in raw_cols):
            ix = poses.set_index([*key, "slice"])
            rx, ry, hd = (ix[c].unstack("slice").reindex(wide.index).to_numpy(float) for c in raw_cols)
            ev["raw_lg_nfa"] = raw_lg_nfa(np.stack([rx, ry], axis=-1), hd)
        means = pd.DataFrame(ev, index=wide.index)
        out = (out.drop(columns=list(ev), errors="ignore")
               .merge(means.reset_index(), on=key, how="outer"))
    for c in EVIDENCE_COLUMNS:
        if c not in out.columns:
            out[c] = np.nan
    return out[key + list(EVIDENCE_COLUMNS)]
