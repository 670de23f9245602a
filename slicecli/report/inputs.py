"""The report's inputs read and cross-checked: retrieval (``RET.csv`` + ``RET.queries.csv``),
ground truth and the localization of the retrieved pairs (``LOC.csv`` + ``LOC.meta.json``),
into one :class:`ReportData`."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from slicecli.errors import SlicecliError
from slicecli.report.conf import ReportInputs
from slicecli.report.tables import flags, read_table, sidecar

#: The LOC.csv columns the report reads (the others are not loaded: memory at VIGOR scale).
LOC_USED = ("query_id", "ref_id", "x", "y", "rank", "lg_nfa", "loc_err_m", "ori_err_deg", "positive", "gt_x", "gt_y",
            "gt_heading")


@dataclass
class ReportData:
    """The checked inputs: tables of :func:`slicecli.report.tables.read_table` (numeric columns
    as float). ``ret``: RET.csv (one row per query and rank); ``retq``: RET.queries.csv; ``gt``:
    the truth; ``loc``: LOC.csv's :data:`LOC_USED` columns plus ``right`` (bool: the pair's
    reference is the query's positive); ``meta``: LOC.meta.json ({} without it); ``notes``:
    lines for report.md; ``rerank``: LOC.rerank.csv's ``query_id``, ``ref_id``, ``posterior``,
    ``rerank_accepted`` where that file holds a posterior rule's selection (``localize
    --rerank-model``), else None."""

    ret: object
    retq: object
    gt: object
    loc: object
    meta: dict
    notes: list
    rerank: object = None
    picked: dict = field(default_factory=dict, repr=False)  # tau -> nfa_selection(tau)
    loc_path: Path | None = None  # LOC.csv itself (its other columns and sidecars: posterior rows)
    rerank_models: list = field(default_factory=list)  # ReportInputs.rerank_models

    def nfa_selection(self, tau: float):
        """The ``nfa`` rule's pick per query (:func:`slicecli.rerank.select` over ``loc``: the
        ``Slice-Loc rerank@K`` row's and the gallery's re-ranking), computed once per ``tau``."""
        if tau not in self.picked:
            from slicecli.rerank import select

            self.picked[tau] = select(self.loc, topk=None, rerank=True, tau=tau) if len(self.loc) else self.loc
        return self.picked[tau]


def load_inputs(inputs: ReportInputs) -> ReportData:
    """Read the retrieval, truth and localization of ``inputs``; one-line errors where they do
    not belong to one run (query ids, positives, LOC pairs that the retrieval never gave)."""
    ret_p, loc_p, gt_p = Path(inputs.retrieval), Path(inputs.loc), Path(inputs.gt)
    retq_p = sidecar(ret_p, ".queries")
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
        disagree = flags(loc["positive"]) != loc["right"].to_numpy()
        if disagree.any():
            r = loc[disagree].iloc[0]
            raise SlicecliError(f"{loc_p}: 'positive' of ({r['query_id']}, {r['ref_id']}) disagrees with {gt_p}")
    meta_p = sidecar(loc_p, ".meta.json")
    meta = {}
    if meta_p.exists():
        try:
            meta = json.loads(meta_p.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise SlicecliError(f"cannot read ({exc.__class__.__name__})", path=meta_p) from None
    else:
        notes.append(f"{meta_p.name} not found: no step-1 row (needs meters_per_pixel).")
    rer = None
    if (meta.get("summary") or {}).get("rerank_mode") == "posterior" and sidecar(loc_p, ".rerank").exists():
        rer = read_table(sidecar(loc_p, ".rerank"), "re-ranked localization CSV",
                         required=("query_id", "ref_id", "posterior", "rerank_accepted"), numeric=("posterior",),
                         usecols=("query_id", "ref_id", "posterior", "rerank_accepted"))
    return ReportData(ret, retq, gt, loc, meta, notes, rer, loc_path=loc_p,
                      rerank_models=list(inputs.rerank_models))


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
