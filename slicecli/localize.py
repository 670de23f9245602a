"""Stage: localize — OSA-CVL over per-slice poses, one row per (query, reference).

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
    for n, idx in by_n.items():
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
    import csv

    from slicecli.atomic import atomic_group
    from slicecli.formats import LOC_COLUMNS, SLICES_COLUMNS, float_text

    out = Path(out)
    side = sidecar_path(out)
    extra = extra_columns or {}
    with atomic_group([out, side]) as (tmp_out, tmp_side):
        with open(tmp_out, "w", newline="") as fo, open(tmp_side, "w", newline="") as fs:
            wo = csv.writer(fo, lineterminator="\n")
            ws = csv.writer(fs, lineterminator="\n")
            wo.writerow(list(LOC_COLUMNS) + list(extra))
            ws.writerow(list(SLICES_COLUMNS) + ["accepted"])
            for i, (q, r) in enumerate(zip(queries, results)):
                acc = "true" if r["accepted"] else "false"
                inl = np.flatnonzero(r["inliers"])
                if keep is None or keep[i]:
                    wo.writerow([q.query_id, q.ref_id, float_text(r["xy"][0]), float_text(r["xy"][1]), float_text(r["heading"]),
                                 float_text(r["lg_nfa"]), len(inl), ";".join(map(str, inl)), acc]
                                + [extra[c][i] for c in extra])
                for k, th in enumerate(r["theta"]):
                    ws.writerow([q.query_id, q.ref_id, k, float_text(th), "true" if r["inliers"][k] else "false", acc])
    return out, side


def main(conf, slice_poses, out) -> Path:
    """Localize every query of a slice-pose CSV; returns the path of LOC.csv.

    conf: :class:`LocalizeConf` or a dict of its fields. Writes ``out`` and
    ``sidecar_path(out)``; both appear only when everything succeeded.
    """
    conf = conf if isinstance(conf, LocalizeConf) else LocalizeConf.from_dict(conf)
    return localize_poses(conf, slice_poses, out).out


def localize_poses(conf: LocalizeConf, slice_poses, out) -> LocalizeStats:
    from slicecli.formats import read_slice_poses

    t0 = time.perf_counter()
    poses = read_slice_poses(slice_poses, skip_bad=conf.skip_bad)
    results = run_osa(poses.queries, conf)
    keep = [bool(r["accepted"]) for r in results] if conf.filter else None
    out, side = write_localization(out, poses.queries, results, keep=keep)
    n_acc = sum(bool(r["accepted"]) for r in results)
    return LocalizeStats(queries=len(results), accepted=n_acc,
                         written=n_acc if conf.filter else len(results), skipped=poses.skipped,
                         seconds=time.perf_counter() - t0, out=out, slices_out=side)
