"""Stage: localize from slice poses (``localize --slice-poses``): OSA-CVL over per-slice poses,
one row per (query, reference).

Entry point :func:`main` (``conf``, slice-pose CSV in, localization CSV out). The CLI command
``slicecli localize --slice-poses`` is a thin layer over it. Image-based localization (slicing
a panorama and estimating the slice poses first) builds on the same writer.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError


@dataclass
class LocalizeConf:
    """Settings of the OSA-CVL stage.

    tau:          acceptance threshold on lg NFA (accepted iff lg_nfa < tau; 0 = 1-meaningful)
    filter:       keep only accepted rows in the output
    null:         background-model JSON file; None = the reference constants
    heading_from: "all" (the paper) or "inliers": slices averaged for the camera heading
    skip_bad:     skip (and count) malformed queries instead of stopping at the first
    backend:      "auto", "numpy" or "numba" (see slicecli.osa.estimate)
    """

    tau: float = 0.0
    filter: bool = False
    null: str | None = None
    heading_from: str = "all"
    skip_bad: bool = False
    backend: str = "auto"

    @classmethod
    def from_dict(cls, d: dict | None) -> "LocalizeConf":
        from slicecli.config import check_keys

        conf = cls(**check_keys(cls, d, "localize"))
        if conf.heading_from not in ("all", "inliers"):
            raise SlicecliError(f"heading_from must be 'all' or 'inliers', got {conf.heading_from!r}")
        return conf


@dataclass
class LocalizeStats:
    queries: int
    accepted: int
    written: int
    skipped: list
    seconds: float
    out: Path
    slices_out: Path


def sidecar_path(out) -> Path:
    """``LOC.csv`` -> ``LOC.slices.csv`` (per-slice theta and inlier flags)."""
    out = Path(out)
    return out.with_name(out.stem + ".slices" + (out.suffix or ".csv"))


def run_osa(queries, conf: LocalizeConf):
    """OSA-CVL for a list of :class:`slicecli.formats.QueryPoses`, batched by slice count.

    Returns one dict per query (same order) with the OSAResult fields of that query.
    """
    from slicecli import osa
    from slicecli.nullmodel import BackgroundModel

    null = BackgroundModel.load(conf.null) if conf.null else BackgroundModel.default()
    results = [None] * len(queries)
    by_n: dict = {}
    for i, q in enumerate(queries):
        by_n.setdefault(len(q.heading), []).append(i)
    for idx in by_n.values():
        xy = np.stack([queries[i].xy for i in idx])
        hd = np.stack([queries[i].heading for i in idx])
        r = osa.estimate(xy, hd, null=null, tau=conf.tau, heading_from=conf.heading_from,
                         backend=conf.backend)
        for j, i in enumerate(idx):
            results[i] = {k: getattr(r, k)[j] for k in ("xy", "heading", "lg_nfa", "inliers",
                                                       "accepted", "theta")}
    return results


def write_localization(out, queries, results, *, keep=None, extra_columns=None):
    """Write LOC.csv and its sidecar LOC.slices.csv together, atomically.

    queries: objects with ``query_id``, ``ref_id``; results: dicts from :func:`run_osa`;
    keep: optional bool per row for LOC.csv (the sidecar keeps every row, with ``accepted``);
    extra_columns: optional ``{name: list of str}`` appended to LOC.csv (truth, errors).
    """
    from slicecli.atomic import atomic_group

    out = Path(out)
    side = sidecar_path(out)
    with atomic_group([out, side]) as (tmp_out, tmp_side):
        with open(tmp_out, "w", newline="") as fo, open(tmp_side, "w", newline="") as fs:
            rows = LocalizationWriter(fo, fs, extra_columns)
            rows.write(queries, results, keep=keep, extra_columns=extra_columns)
    return out, side


class LocalizationWriter:
    """Rows of LOC.csv (``fo``) and its sidecar LOC.slices.csv (``fs``), open text files, written
    chunk by chunk: the header at construction, then :meth:`write` per chunk of queries."""

    def __init__(self, fo, fs, extra_columns=None):
        import csv

        from slicecli.formats import LOC_COLUMNS, SLICES_COLUMNS

        self.wo = csv.writer(fo, lineterminator="\n")
        self.ws = csv.writer(fs, lineterminator="\n")
        self.wo.writerow(list(LOC_COLUMNS) + list(extra_columns or {}))
        self.ws.writerow(list(SLICES_COLUMNS) + ["accepted"])

    def write(self, queries, results, *, keep=None, extra_columns=None):
        """queries / results / keep / extra_columns of one chunk, as :func:`write_localization`."""
        from slicecli.formats import float_text

        extra = extra_columns or {}
        wo, ws = self.wo, self.ws
        for i, (q, r) in enumerate(zip(queries, results)):
            acc = "true" if r["accepted"] else "false"
            inl = np.flatnonzero(r["inliers"])
            if keep is None or keep[i]:
                wo.writerow([q.query_id, q.ref_id, float_text(r["xy"][0]), float_text(r["xy"][1]), float_text(r["heading"]),
                             float_text(r["lg_nfa"]), len(inl), ";".join(map(str, inl)), acc]
                            + [extra[c][i] for c in extra])
            for k, th in enumerate(r["theta"]):
                ws.writerow([q.query_id, q.ref_id, k, float_text(th), "true" if r["inliers"][k] else "false", acc])


def main(conf, slice_poses, out) -> Path:
    """Localize every query of a slice-pose CSV; returns the path of LOC.csv.

    conf: :class:`LocalizeConf` or a dict of its fields. Writes ``out`` and
    ``sidecar_path(out)``; both appear only when everything succeeded.
    """
    conf = conf if isinstance(conf, LocalizeConf) else LocalizeConf.from_dict(conf)
    return localize_poses(conf, slice_poses, out).out


def localize_poses(conf: LocalizeConf, slice_poses, out) -> LocalizeStats:
    """Stream the file in chunks (bounded memory, pandas' C reader) when it is regular -- every
    query's rows contiguous, well formed -- which files written by slicecli and import-poses are;
    otherwise read it whole with the checking reader, which also names any problem. Both give the
    same rows, bit for bit."""
    from slicecli.formats import read_slice_poses

    t0 = time.perf_counter()
    p = Path(slice_poses)
    import os

    stream = not os.environ.get("SLICECLI_NO_STREAM")  # the whole-file path, for comparisons
    if stream and not conf.skip_bad and p.is_file() and p.stat().st_size >= STREAM_MIN_BYTES:
        try:
            return _localize_streaming(conf, slice_poses, out, t0)
        except _Irregular:
            pass
    poses = read_slice_poses(slice_poses, skip_bad=conf.skip_bad)
    results = run_osa(poses.queries, conf)
    keep = [bool(r["accepted"]) for r in results] if conf.filter else None
    out, side = write_localization(out, poses.queries, results, keep=keep)
    n_acc = sum(bool(r["accepted"]) for r in results)
    return LocalizeStats(queries=len(results), accepted=n_acc,
                         written=n_acc if conf.filter else len(results), skipped=poses.skipped,
                         seconds=time.perf_counter() - t0, out=out, slices_out=side)


# --------------------------------------------------------------------------------------------
# streaming (bounded memory): chunks of whole queries through OSA-CVL, outputs appended
STREAM_ROWS = 240_000  # rows per chunk read (20k queries of 12 slices; ~60 MB in flight)
STREAM_MIN_BYTES = 8 << 20  # smaller files: the whole-file reader is faster (no second pass)


class _Irregular(Exception):
    """The fast path cannot take this file; the checking reader will (and names any problem)."""


def _header(path: Path):
    import csv

    try:
        with open(path, "r", encoding="utf-8-sig", newline="") as fh:
            for line in fh:
                if line.strip():
                    return [c.strip() for c in next(csv.reader([line]))]
    except (OSError, UnicodeDecodeError, csv.Error):
        raise _Irregular from None
    raise _Irregular


def _chunks(path, cols, dtypes, rows=STREAM_ROWS):
    import pandas as pd

    # floats must parse as Python's float() does (bit-identical rows): pandas >= 3 does by
    # default (and deprecates the switch); older versions need the round-trip parser
    exact = {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}
    try:
        reader = pd.read_csv(path, usecols=cols, dtype=dtypes, keep_default_na=False, na_values=[""],
                             skip_blank_lines=True, encoding="utf-8-sig", chunksize=rows, engine="c", **exact)
        for df in reader:
            yield df
    except (ValueError, OverflowError, UnicodeDecodeError, pd.errors.ParserError, pd.errors.EmptyDataError):
        raise _Irregular from None


def _group_sizes(path, has_ref):
    """Pass 1: the row count of every (query, ref) group in file order; groups must be contiguous."""
    cols = ["query_id"] + (["ref_id"] if has_ref else [])
    sizes, seen, last, run = [], set(), None, 0
    for df in _chunks(path, cols, {c: str for c in cols}):
        if df.isna().to_numpy().any():
            raise _Irregular
        q = df["query_id"].to_numpy()
        r = df["ref_id"].to_numpy() if has_ref else None
        diff = q[1:] != q[:-1]
        if has_ref:
            diff |= r[1:] != r[:-1]
        change = np.flatnonzero(diff) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [len(q)]])
        for s, e in zip(starts, ends):
            # rows of a run are equal as written; the reader strips cells, so compare stripped keys
            key = (q[s].strip(), r[s].strip() if has_ref else "")
            if not key[0]:
                raise _Irregular
            if key == last:
                run += e - s
                continue
            if last is not None:
                sizes.append(run)
            if key in seen:
                raise _Irregular  # a query's rows are split: the checking reader groups them
            seen.add(key)
            last, run = key, e - s
    if last is None:
        raise _Irregular
    sizes.append(run)
    return np.asarray(sizes, dtype=np.int64)


def _localize_streaming(conf: LocalizeConf, slice_poses, out, t0) -> LocalizeStats:
    import pandas as pd

    from slicecli import osa
    from slicecli.atomic import atomic_group
    from slicecli.formats import LOC_COLUMNS, SLICE_POSE_COLUMNS, SLICES_COLUMNS, float_text
    from slicecli.nullmodel import BackgroundModel

    path = Path(slice_poses)
    if not path.is_file():
        raise _Irregular
    header = _header(path)
    if any(c not in header for c in SLICE_POSE_COLUMNS) or len(set(header)) != len(header):
        raise _Irregular
    has_ref = "ref_id" in header
    sizes = _group_sizes(path, has_ref)
    if (sizes < 3).any():
        raise _Irregular
    ns, counts = np.unique(sizes, return_counts=True)
    total_by_n = dict(zip(ns.tolist(), counts.tolist()))
    null = BackgroundModel.load(conf.null) if conf.null else BackgroundModel.default()

    def backend_for(n):  # the whole-file rule of osa.estimate's "auto", per slice count
        if conf.backend != "auto":
            return conf.backend
        return "numba" if total_by_n[n] >= osa.NUMBA_MIN_QUERIES and osa.numba_available() else "numpy"

    cols = ["query_id", "slice", "x", "y", "heading"] + (["ref_id"] if has_ref else [])
    dtypes = {"query_id": str, "ref_id": str, "slice": np.int64, "x": np.float64, "y": np.float64,
              "heading": np.float64}
    out = Path(out)
    side = sidecar_path(out)
    n_q = n_acc = 0
    gi = 0  # next group index
    buf = None
    with atomic_group([out, side]) as (tmp_out, tmp_side):
        with open(tmp_out, "w", newline="") as fo, open(tmp_side, "w", newline="") as fs:
            fo.write(",".join(LOC_COLUMNS) + "\n")
            fs.write(",".join(list(SLICES_COLUMNS) + ["accepted"]) + "\n")

            def flush(df, final=False):
                nonlocal gi, n_q, n_acc
                # the complete groups at the head of df
                take, rows = gi, 0
                while take < len(sizes) and rows + sizes[take] <= len(df):
                    rows += int(sizes[take])
                    take += 1
                if final and rows != len(df):
                    raise _Irregular
                if take == gi:
                    return df
                head, rest = df.iloc[:rows], df.iloc[rows:]
                g = sizes[gi:take]
                gi = take
                _write_groups(head, g, conf, null, backend_for, fo, fs, float_text, osa, has_ref, stats)
                return rest

            stats = {"q": 0, "acc": 0, "written": 0}
            for df in _chunks(path, cols, dtypes):
                if df[["x", "y", "heading"]].isna().to_numpy().any() or df["query_id"].isna().any():
                    raise _Irregular
                if not np.isfinite(df[["x", "y", "heading"]].to_numpy()).all() or (df["slice"].to_numpy() < 0).any():
                    raise _Irregular
                buf = df if buf is None else pd.concat([buf, df], ignore_index=True)
                buf = flush(buf)
            if buf is not None and len(buf):
                flush(buf, final=True)
            if gi != len(sizes):
                raise _Irregular
    return LocalizeStats(queries=stats["q"], accepted=stats["acc"], written=stats["written"], skipped=[],
                         seconds=time.perf_counter() - t0, out=out, slices_out=side)


def _write_groups(df, sizes, conf, null, backend_for, fo, fs, float_text, osa, has_ref, stats):
    """OSA-CVL on the complete groups ``df`` (rows in file order, ``sizes`` rows each) and their
    LOC.csv / sidecar rows, in file order."""
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    sl = df["slice"].to_numpy()
    qid = df["query_id"].to_numpy()
    rid = df["ref_id"].to_numpy() if has_ref else None
    xy_all = df[["x", "y"]].to_numpy()
    hd_all = df["heading"].to_numpy()
    results = [None] * len(sizes)
    for n in np.unique(sizes):
        idx = np.flatnonzero(sizes == n)
        rows = (starts[idx][:, None] + np.arange(n)[None, :])  # (k, n) row indices
        s = sl[rows]
        order = np.argsort(s, axis=1, kind="stable")
        if not (np.take_along_axis(s, order, axis=1) == np.arange(n)[None, :]).all():
            raise _Irregular  # slices are not 0..n-1 exactly once
        rows = np.take_along_axis(rows, order, axis=1)
        xy = xy_all[rows]  # (k, n, 2)
        if (xy == xy[:, :1]).all(axis=(1, 2)).any():
            raise _Irregular  # degenerate: the checking reader names it
        r = osa.estimate(xy, hd_all[rows], null=null, tau=conf.tau, heading_from=conf.heading_from,
                         backend=backend_for(int(n)))
        for j, i in enumerate(idx):
            results[i] = (r.xy[j], r.heading[j], r.lg_nfa[j], r.inliers[j], r.accepted[j], r.theta[j])
    # repr is float_text for Python floats (shortest round trip, inf spelt out): used directly here
    lo, ls = [], []
    for i, st in enumerate(starts):
        q, ref = _csv(qid[st].strip()), _csv(rid[st].strip() if rid is not None else "")
        xyq, hq, nfa, inl, acc, th = results[i]
        a = "true" if acc else "false"
        flags = ["true" if f else "false" for f in inl.tolist()]
        if not conf.filter or acc:
            ii = [str(k) for k, f in enumerate(flags) if f == "true"]
            lo.append(f"{q},{ref},{float_text(xyq[0])},{float_text(xyq[1])},{float_text(hq)},"
                      f"{float_text(nfa)},{len(ii)},{';'.join(ii)},{a}\n")
            stats["written"] += 1
        pre = f"{q},{ref},"
        ls.append("".join(f"{pre}{k},{t!r},{f},{a}\n" for k, (t, f) in enumerate(zip(th.tolist(), flags))))
        stats["q"] += 1
        stats["acc"] += bool(acc)
    fo.write("".join(lo))
    fs.write("".join(ls))


def _csv(v: str) -> str:
    """A CSV field as the csv module writes it (quoted only when needed)."""
    if any(c in v for c in ',"\n\r'):
        return '"' + v.replace('"', '""') + '"'
    return v
