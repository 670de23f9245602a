"""Readers and writers of the project's CSV files (SPEC sections 5.2 and 5.3).

Readers check everything a user can get wrong and raise :class:`SlicecliError` naming the file
and the line or query. Writers go through :mod:`slicecli.atomic`.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError, first_line

SLICE_POSE_COLUMNS = ("query_id", "slice", "x", "y", "heading")
SLICE_POSE_OPTIONAL = ("ref_id", "score")
LOC_COLUMNS = ("query_id", "ref_id", "x", "y", "heading", "lg_nfa", "n_inliers", "inliers", "accepted")
SLICES_COLUMNS = ("query_id", "ref_id", "slice", "theta", "inlier")


def read_text_table(path, *, kind: str = "CSV file"):
    """Read a text CSV: returns ``(header, rows, row_lines, header_line)``.

    Rejects a missing path, a directory, binary content, non-UTF-8 text and an empty file with
    one-line errors. ``rows`` are lists of stripped strings; blank lines are skipped, and the
    1-based line number of each row is kept in ``row_lines``.
    """
    path = Path(path)
    if not path.exists():
        raise SlicecliError(f"{kind} not found", path=path)
    if path.is_dir():
        raise SlicecliError(f"expected a {kind}, got a directory", path=path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SlicecliError(f"cannot read {kind} ({exc.strerror or exc})", path=path) from None
    if b"\x00" in raw[:65536]:
        raise SlicecliError(f"not a text {kind} (binary data)", path=path)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise SlicecliError(f"not a UTF-8 text {kind} (byte {exc.start})", path=path) from None
    if not text.strip():
        raise SlicecliError(f"empty {kind}", path=path)
    reader = csv.reader(io.StringIO(text, newline=""))
    header = None
    rows, lines = [], []
    try:
        for rec in reader:
            if not rec or all(not c.strip() for c in rec):
                continue
            if header is None:
                header = [c.strip() for c in rec]
                header_line = reader.line_num
                continue
            rows.append([c.strip() for c in rec])
            lines.append(reader.line_num)
    except csv.Error as exc:
        raise SlicecliError(f"malformed CSV ({exc})", path=path, line=reader.line_num) from None
    if header is None:
        raise SlicecliError(f"empty {kind}", path=path)
    return header, rows, lines, header_line


@dataclass
class QueryPoses:
    """Slice poses of one (query, reference) pair; arrays ordered by slice index."""

    query_id: str
    ref_id: str
    xy: np.ndarray  # (n, 2) tile px
    heading: np.ndarray  # (n,) deg
    score: np.ndarray | None = None  # (n,)
    lines: list = field(default_factory=list)


@dataclass
class SlicePosesFile:
    """What a slice-poses CSV (SPEC 5.2) holds: its queries in file order and the skipped ones."""

    queries: list  # list[QueryPoses], in order of first appearance
    skipped: list  # list[str]: one message per skipped query (only with skip_bad)
    path: Path


def parse_number(value: str, col: str, where: dict) -> float:
    """``value`` of column ``col`` as a finite float; else a SlicecliError at ``where`` (path, line, ...)."""
    try:
        v = float(value)
    except ValueError:
        shown = value if len(value) <= 20 else value[:17] + "..."
        raise SlicecliError(f"column '{col}' is not a number ({shown!r})", **where) from None
    if not math.isfinite(v):
        raise SlicecliError(f"column '{col}' is not finite ({value!r})", **where)
    return v


def read_slice_poses(path, *, skip_bad: bool = False) -> SlicePosesFile:
    """Read a slice-pose CSV (SPEC 5.2): ``query_id,slice,x,y,heading`` [+ ``ref_id``, ``score``].

    Every query (with its ``ref_id``, if present) must list slices ``0..n-1`` exactly once,
    ``n >= 3``, with finite numbers, and not all scene points identical. With ``skip_bad`` a
    query with such a problem is skipped and reported in ``skipped`` instead of raising; problems
    with the file as a whole (missing, binary, empty, missing columns) always raise.
    """
    path = Path(path)
    header, rows, lines, header_line = read_text_table(path, kind="slice-pose CSV")
    missing = [c for c in SLICE_POSE_COLUMNS if c not in header]
    if missing:
        raise SlicecliError(f"missing column(s) {', '.join(missing)}; need {','.join(SLICE_POSE_COLUMNS)}"
                            f" (found {','.join(header)})", path=path, line=header_line)
    dup = sorted({c for c in header if header.count(c) > 1})
    if dup:
        raise SlicecliError(f"duplicate column(s) {', '.join(dup)}", path=path, line=header_line)
    if not rows:
        raise SlicecliError("no data rows after the header", path=path)
    col = {c: header.index(c) for c in header}
    has_ref = "ref_id" in col
    has_score = "score" in col
    ncol = len(header)

    groups: dict = {}
    bad: dict = {}
    for rec, line in zip(rows, lines):
        if len(rec) != ncol:
            err = SlicecliError(f"expected {ncol} fields, got {len(rec)}", path=path, line=line)
            key = (rec[0] if rec else "", "")
            if not skip_bad or not rec:
                raise err
            bad.setdefault(key, str(err))
            continue
        qid = rec[col["query_id"]]
        rid = rec[col["ref_id"]] if has_ref else ""
        key = (qid, rid)
        try:
            if not qid:
                raise SlicecliError("empty query_id", path=path, line=line)
            where = dict(path=path, line=line, query=qid if not rid else f"{qid} (ref {rid})")
            s_raw = rec[col["slice"]]
            try:
                s = int(s_raw)
            except ValueError:
                raise SlicecliError(f"column 'slice' is not an integer ({s_raw!r})", **where) from None
            if s < 0:
                raise SlicecliError(f"column 'slice' is negative ({s})", **where)
            vals = [parse_number(rec[col[c]], c, where) for c in ("x", "y", "heading")]
            sc = parse_number(rec[col["score"]], "score", where) if has_score else math.nan
        except SlicecliError as err:
            if not skip_bad:
                raise
            bad.setdefault(key, str(err))
            continue
        groups.setdefault(key, []).append((s, vals, sc, line))

    queries, skipped = [], []
    for key in list(dict.fromkeys(list(groups) + list(bad))):
        qid, rid = key
        label = qid if not rid else f"{qid} (ref {rid})"
        if key in bad:
            skipped.append(bad[key])
            continue
        items = groups[key]
        try:
            q = _make_query(qid, rid, items, path, label, has_score)
        except SlicecliError as err:
            if not skip_bad:
                raise
            skipped.append(str(err))
            continue
        queries.append(q)
    if not queries:
        raise SlicecliError(f"no usable query ({len(skipped)} skipped; first: {skipped[0]})"
                            if skipped else "no usable query", path=path)
    return SlicePosesFile(queries=queries, skipped=skipped, path=path)


def _make_query(qid, rid, items, path, label, has_score):
    seen = {}
    for s, _, _, line in items:
        if s in seen:
            raise SlicecliError(f"duplicate slice {s} (lines {seen[s]} and {line})", path=path, query=label)
        seen[s] = line
    n = len(items)
    if n < 3:
        raise SlicecliError(f"{n} slice(s); OSA-CVL needs at least 3", path=path, query=label)
    want = set(range(n))
    if set(seen) != want:
        gaps = sorted(want - set(seen))
        extra = sorted(set(seen) - want)
        detail = f"missing slice(s) {', '.join(map(str, gaps[:5]))}" if gaps else ""
        if extra:
            detail += ("; " if detail else "") + f"unexpected slice(s) {', '.join(map(str, extra[:5]))}"
        raise SlicecliError(f"slices must be 0..{n - 1} for {n} rows: {detail}", path=path, query=label)
    items = sorted(items, key=lambda it: it[0])
    xy = np.array([it[1][:2] for it in items], dtype=np.float64)
    hd = np.array([it[1][2] for it in items], dtype=np.float64)
    if np.all(xy == xy[0]):
        raise SlicecliError(f"all {n} scene points are identical ({xy[0, 0]:g}, {xy[0, 1]:g}); "
                            "degenerate slice poses", path=path, query=label)
    score = np.array([it[2] for it in items]) if has_score else None
    return QueryPoses(qid, rid, xy, hd, score, [it[3] for it in items])


def write_slice_poses(path, records) -> Path:
    """Write a slice-pose CSV from ``(query_id, ref_id, xy (n,2), heading (n,), score|None)``."""
    from slicecli.atomic import atomic_open

    records = list(records)
    with_ref = any(r[1] for r in records)
    with_score = any(r[4] is not None for r in records)
    cols = list(SLICE_POSE_COLUMNS) + (["ref_id"] if with_ref else []) + (["score"] if with_score else [])
    with atomic_open(path, newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(cols)
        for qid, rid, xy, hd, sc in records:
            for i in range(len(hd)):
                row = [qid, i, float_text(xy[i, 0]), float_text(xy[i, 1]), float_text(hd[i])]
                if with_ref:
                    row.append(rid)
                if with_score:
                    row.append(float_text(sc[i]) if sc is not None else "")
                w.writerow(row)
    return Path(path)


def float_text(v) -> str:
    """A float as text that reads back bit-identical: the shortest round-trip form (``repr``),
    ``inf``/``-inf``/``nan`` spelt out. Every number slicecli writes goes through here."""
    v = float(v)
    if v == math.inf:
        return "inf"
    if v == -math.inf:
        return "-inf"
    return repr(v)


def load_npy(path, kind: str = ".npy array") -> np.ndarray:
    """``np.load`` without pickles; any unreadable file (numpy raises ValueError, OSError,
    EOFError, even SyntaxError on a mangled header) is a one-line SlicecliError naming it."""
    path = Path(path)
    if not path.is_file():
        raise SlicecliError(f"{kind} not found", path=path)
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # numpy's note on Python-2 headers: not the user's concern
            return np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 (numpy's header parser raises anything)
        msg = first_line(exc)
        raise SlicecliError(f"not a readable {kind} ({msg[:80]})", path=path) from None


def file_digest(path) -> str:
    """SHA-256 of a file's bytes, first 16 hex digits (read in 1 MiB blocks)."""
    import hashlib

    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]
