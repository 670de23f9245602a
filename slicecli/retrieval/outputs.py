"""The files of the retrieve stage: writing them from a :class:`~slicecli.retrieval.stage.RetrieveResult`
and reading ``RET.csv`` back (for localization).

Outputs (written together, atomically):

* ``RET.csv``: ``query_id,rank,ref_id,score`` (rank 1-based, best first, ``ref_id`` = tile
  file name, ``score`` = inner product of L2-normalised embeddings); with GPS also
  ``gps_dist_m,gps_ok`` (metres from the query's GPS fix to the tile centre, and whether that is
  within the radius).
* ``RET.queries.csv``: one row per query: ``query_id,positive,pos_rank,hit_rank`` (tiles scoring
  strictly above the positive, all / without the semi-positives; 0 = first) and with GPS
  ``gps_lat,gps_lon,gps_error_m,top1_gps_dist_m,gps_rejected``.
* ``RET.metrics.json``: R@1/5/10/1% and hit rate (percent, SPEC section 6), the run's settings
  and, with GPS, the gating counts.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError


def output_paths(out) -> tuple:
    """``RET.csv`` -> (``RET.csv``, ``RET.queries.csv``, ``RET.metrics.json``)."""
    out = Path(out)
    stem = out.name[:-4] if out.name.endswith(".csv") else out.name
    return out, out.with_name(stem + ".queries.csv"), out.with_name(stem + ".metrics.json")


def write_outputs(res, out) -> tuple:
    """Write RET.csv, RET.queries.csv and RET.metrics.json of ``res`` (a
    :class:`~slicecli.retrieval.stage.RetrieveResult`) together, atomically; returns their paths."""
    import csv

    from slicecli.atomic import atomic_group
    from slicecli.formats import float_text

    paths = output_paths(out)
    with atomic_group(paths) as (t_ret, t_q, t_m):
        with open(t_ret, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(["query_id", "rank", "ref_id", "score"] + (["gps_dist_m", "gps_ok"] if res.gps else []))
            for qi, q in enumerate(res.query_ids):
                for r in range(res.ids.shape[1]):
                    t = res.ids[qi, r]
                    if t < 0:
                        break
                    row = [q, r + 1, res.db.ids[t], float_text(res.scores[qi, r])]
                    if res.gps:
                        row += [float_text(res.gps['dist'][qi, r]), "true" if res.gps["ok"][qi, r] else "false"]
                    w.writerow(row)
        with open(t_q, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(["query_id", "positive", "pos_rank", "hit_rank"]
                       + (["gps_lat", "gps_lon", "gps_error_m", "top1_gps_dist_m", "gps_rejected"] if res.gps else []))
            for qi, q in enumerate(res.query_ids):
                row = [q, res.db.ids[res.positive[qi]], int(res.rank[qi]), int(res.rank_hit[qi])]
                if res.gps:
                    g = res.gps
                    has = res.ids[qi, 0] >= 0
                    row += [float_text(g['lat'][qi]), float_text(g['lon'][qi]), float_text(g['error_m'][qi]),
                            float_text(g['dist'][qi, 0]) if has else "",
                            ("false" if g["ok"][qi, 0] else "true") if has else "true"]
                w.writerow(row)
        m = dict(res.metrics)
        m["seconds"] = dict(res.seconds)
        t_m.write_text(json.dumps(_jsonable(m), indent=1, allow_nan=True) + "\n", encoding="utf-8")
    return paths


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, (np.floating, np.integer)):
        return _jsonable(x.item())
    return x


def read_retrieval(path):
    """Read ``RET.csv`` -> ``{query_id: [(ref_id, score), ...]}`` in rank order (for localization)."""
    from slicecli.formats import parse_number, read_text_table

    path = Path(path)
    header, rows, lines, hl = read_text_table(path, kind="retrieval CSV")
    need = ("query_id", "rank", "ref_id", "score")
    miss = [c for c in need if c not in header]
    if miss:
        raise SlicecliError(f"missing column(s) {', '.join(miss)}; need {','.join(need)}", path=path, line=hl)
    c = {k: header.index(k) for k in header}
    out: dict = {}
    for rec, line in zip(rows, lines):
        if len(rec) != len(header):
            raise SlicecliError(f"expected {len(header)} fields, got {len(rec)}", path=path, line=line)
        where = dict(path=path, line=line, query=rec[c["query_id"]])
        try:
            rk = int(rec[c["rank"]])
        except ValueError:
            raise SlicecliError(f"column 'rank' is not an integer ({rec[c['rank']]!r})", **where) from None
        out.setdefault(rec[c["query_id"]], []).append((rk, rec[c["ref_id"]],
                                                     parse_number(rec[c["score"]], "score", where)))
    return {q: [(r, s) for _, r, s in sorted(v)] for q, v in out.items()}


def read_gps_distances(path):
    """RET.csv's ``query_id``, ``rank``, ``gps_dist_m`` (m) as a DataFrame (the re-ranker's GPS
    feature, for calibration and selection alike); no GPS column: a one-line error."""
    import pandas as pd

    try:
        r = pd.read_csv(path, dtype={"query_id": str}, usecols=lambda c: c in ("query_id", "rank", "gps_dist_m"))
    except FileNotFoundError:
        raise SlicecliError("retrieval CSV not found", path=path) from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError, ValueError) as exc:
        raise SlicecliError(f"not a retrieval CSV ({str(exc).splitlines()[0]})", path=path) from None
    if "gps_dist_m" not in r.columns or "rank" not in r.columns:
        raise SlicecliError("no gps_dist_m column (retrieve with --gps or --gps-noise-m)", path=path)
    r["rank"] = pd.to_numeric(r["rank"], errors="coerce")
    return r
