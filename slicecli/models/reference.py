"""The model cards' REFERENCE checks: each shipped model, run on the bundled sample city exactly
as its card's ``REFERENCE:`` line says, reproduces the card's numbers within the float tolerance
of another x86-64 CPU (:func:`check`). ``slicecli models`` runs them to say whether a model
works on this machine as it did where it was trained; the tests run them too.

The lines (one regex per kind of model; a card without its line fails its check):

* ``slice`` (bev-net, ccvpe slice nets): ``REFERENCE: city C, split S, first N panoramas, rotation
  noise R, seed D: median slice scene-position error E m, P % < 3 m, median slice heading error
  H deg`` and, for a model with a no-match output, ``REFERENCE no-match: K of M slices`` (the
  slices replaced by the NFA's null: by the model's own calibration where it ships one);
* ``single`` (a whole-panorama ccvpe net, run beside its slice net): ``... median single-shot
  camera error E m, median single-shot heading error H deg``;
* ``retrieval``: ``REFERENCE: city C, split S: R@1 a R@5 b R@10 c R@1% d (Q queries x T tiles)``.
"""

from __future__ import annotations

import csv
import json
import re
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError, first_line
from slicecli.models.catalog import MODELS, ShippedModel, get_model, sample_root

_HEAD = r"REFERENCE: city (\w+), split (\w+), first (\d+) panoramas, rotation noise (\d+), seed (\d+): "
SLICE_LINE = re.compile(_HEAD + r"median slice scene-position error ([0-9.]+) m, ([0-9.]+) % < 3 m, "
                        r"median slice heading error ([0-9.]+) deg")
NO_MATCH_LINE = re.compile(r"REFERENCE no-match: (\d+) of (\d+) slices")
SINGLE_LINE = re.compile(_HEAD + r"median single-shot camera error ([0-9.]+) m, "
                         r"median single-shot heading error ([0-9.]+) deg")
RETRIEVAL_LINE = re.compile(r"REFERENCE: city (\w+), split (\w+): R@1 ([0-9.]+) R@5 ([0-9.]+) R@10 ([0-9.]+) "
                            r"R@1% ([0-9.]+) \((\d+) queries x (\d+) tiles\)")


@dataclass(frozen=True)
class SliceTolerance:
    """How far another CPU's float rounding may move a slice model's reference numbers: the
    median slice error (m), the share < 3 m (slices of slack, plus the card's print rounding),
    the median heading (deg) and the no-match count (slices)."""

    median_m: float
    share_slices: int
    share_print: float
    heading_deg: float
    no_match_slices: int


TOLERANCES = {
    # bev-net: float32 convolutions and FFTs differ by ~1e-6 relative across x86-64 CPUs; the
    # outputs are continuous in the scores (sub-cell parabola: < 1e-3 m per 1e-6) except where two
    # cells or headings tie to 1e-6, so the median within 0.05 m, the share within one slice, the
    # heading within 0.5 deg (a heading halving step is 3.75 deg); the no-match count exact (p
    # moves by ~7e-6; the card's nearest p is 0.0006 from the threshold, 80 times more)
    "bev-net": SliceTolerance(0.05, 1, 0.05, 0.5, 0),
    # ccvpe: an argmax over heatmap pixels can move by a pixel on a near-tie: two slices of slack
    # in the share, 0.3 m on the median, 1 deg on the heading, one slice near p = 0.5
    "ccvpe": SliceTolerance(0.3, 2, 0.0, 1.0, 1),
}
SINGLE_TOLERANCE = (0.6, 1.0)  # m, deg: an argmax moving by one output pixel (0.55 m here) on a near-tie
RETRIEVAL_TIE = 1e-5  # float32 cosine rounding of unit 64-d embeddings: a closer pair of scores may swap


@dataclass
class Check:
    """One model's REFERENCE check: ``ok``, ``detail`` (what was measured against the card, or
    why it failed) and ``seconds``."""

    name: str
    ok: bool
    detail: str
    seconds: float


def _line(model: ShippedModel, pattern):
    text = model.card.read_text(encoding="utf-8")
    m = pattern.search(text)
    if not m:
        raise SlicecliError("the model card lacks its REFERENCE line", path=model.card)
    return m, text


def _localize(out: Path, m, estimator: str, est_conf: dict, null, single_shot: bool):
    from slicecli.localize import ImageLocalizeConf, run

    city, split, limit, noise, seed = m.group(1), m.group(2), int(m.group(3)), float(m.group(4)), int(m.group(5))
    conf = ImageLocalizeConf.from_dict(dict(estimator=estimator, estimator_conf=est_conf, limit=limit,
                                            rotation_noise=noise, seed=seed, single_shot=single_shot,
                                            null=str(null) if null else None))
    res = run(conf, sample_root(), city, split, out / "loc.csv", progress=False)
    return Path(res["loc"])


def _heading_errors(loc: Path, poses) -> np.ndarray:
    with open(loc, newline="", encoding="utf-8") as fh:
        gt = {r["query_id"]: float(r["gt_heading"]) for r in csv.DictReader(fh)}
    return np.array([abs((float(r["heading"]) - gt[r["query_id"]] + 180) % 360 - 180) for r in poses])


def _rows(path: Path) -> list:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def check_slice(model: ShippedModel, work: Path) -> str:
    """A slice model's card against a localize run (returns the detail; raises on a mismatch)."""
    m, text = _line(model, SLICE_LINE)
    tol = TOLERANCES[model.family]
    est = {"weights": str(model.path)}
    if model.family == "ccvpe":
        est["device"] = "cpu"
    loc = _localize(work, m, model.family, est, model.null_path, single_shot=False)
    poses = _rows(loc.with_name(loc.stem + ".poses.csv"))
    e = np.array([float(r["slice_err_m"]) for r in poses])
    d = _heading_errors(loc, poses)
    med, share, ori = float(m.group(6)), float(m.group(7)), float(m.group(8))
    got = (float(np.median(e)), 100.0 * float(np.mean(e < 3)), float(np.median(d)))
    detail = (f"median slice error {got[0]:.2f} m (card {med}), {got[1]:.1f} % < 3 m (card {share}), "
              f"heading {got[2]:.2f} deg (card {ori})")
    bad = []
    if abs(got[0] - med) >= tol.median_m:
        bad.append(f"median slice error off by more than {tol.median_m} m")
    if abs(got[1] - share) > 100.0 * tol.share_slices / e.size + tol.share_print:
        bad.append(f"share < 3 m off by more than {tol.share_slices} slice(s)")
    if abs(got[2] - ori) >= tol.heading_deg:
        bad.append(f"median heading off by more than {tol.heading_deg} deg")
    k = NO_MATCH_LINE.search(text)
    if model.null is not None and not k:
        raise SlicecliError("the model card lacks its no-match REFERENCE line", path=model.card)
    if k:
        score = np.array([float(r["score"]) for r in poses])  # 1 - p(no match)
        if model.match:  # the model's own calibrated decision (estimators.match) on the logit it wrote
            from slicecli.estimators.match import MatchCalibration

            cal = MatchCalibration.read(model.match_path)
            n = int(cal.replaced(np.array([float(r["match_logit"]) for r in poses])).sum())
        else:
            n = int((score <= 0.5).sum())
        detail += f", no-match {n} of {score.size} (card {k.group(1)} of {k.group(2)})"
        if score.size != int(k.group(2)) or abs(n - int(k.group(1))) > tol.no_match_slices:
            bad.append("no-match slices differ from the card")
    if bad:
        raise SlicecliError(f"{'; '.join(bad)}: {detail}")
    return detail


def check_single(model: ShippedModel, work: Path) -> str:
    """A single-shot network's card, run beside its slice network (the card's pairing)."""
    m, _ = _line(model, SINGLE_LINE)
    est = {"weights": str(get_model(model.slice_model).path), "single_weights": str(model.path), "device": "cpu"}
    loc = _localize(work, m, "ccvpe", est, None, single_shot=True)
    ss = _rows(loc.with_name(loc.stem + ".single.csv"))
    if len(ss) != int(m.group(3)):
        raise SlicecliError(f"{len(ss)} single-shot rows for the card's {m.group(3)} panoramas")
    e = float(np.median([float(r["loc_err_m"]) for r in ss]))
    d = float(np.median([float(r["ori_err_deg"]) for r in ss]))
    med, ori = float(m.group(6)), float(m.group(7))
    detail = f"median single-shot error {e:.2f} m (card {med}), heading {d:.2f} deg (card {ori})"
    if abs(e - med) >= SINGLE_TOLERANCE[0] or abs(d - ori) >= SINGLE_TOLERANCE[1]:
        raise SlicecliError(f"off by more than {SINGLE_TOLERANCE[0]} m / {SINGLE_TOLERANCE[1]} deg: {detail}")
    return detail


def check_retrieval(model: ShippedModel, work: Path) -> str:
    """A retrieval model's card against ``retrieve --encoder learned`` (exact, except a query whose
    positive sits at rank k or k + 1 with the two scores within float32 rounding: it may move
    across R@k on another CPU, one query of slack each; + 0.005: the card prints two decimals)."""
    import pandas as pd

    from slicecli.retrieval import RetrieveConf, main as retrieve_main

    m, _ = _line(model, RETRIEVAL_LINE)
    out = work / "ret.csv"
    conf = RetrieveConf.from_dict(dict(encoder="learned", weights=str(model.path), encoder_opts={"threads": 1},
                                       topk=12, progress=False))
    retrieve_main(conf, sample_root(), m.group(1), m.group(2), out)
    got = json.loads((work / "ret.metrics.json").read_text())
    if (got["queries"], got["tiles"]) != (int(m.group(7)), int(m.group(8))):
        raise SlicecliError(f"{got['queries']} queries x {got['tiles']} tiles, card {m.group(7)} x {m.group(8)}")
    ret = pd.read_csv(out, dtype={"query_id": str})
    qs = pd.read_csv(work / "ret.queries.csv", dtype={"query_id": str})
    scores = {q: g.sort_values("rank").score.to_numpy() for q, g in ret.groupby("query_id")}
    k1 = max(1, got["tiles"] // 100)
    parts, bad = [], []
    for key, g, kk in (("R@1", 3, 1), ("R@5", 4, 5), ("R@10", 5, 10), ("R@1%", 6, k1)):
        near = sum(1 for q, r in zip(qs.query_id, qs.pos_rank) if r in (kk, kk + 1)
                   and abs(scores[q][kk - 1] - scores[q][kk]) < RETRIEVAL_TIE)
        parts.append(f"{key} {got[key]:.2f} (card {m.group(g)})")
        if abs(got[key] - float(m.group(g))) > near * 100.0 / got["queries"] + 0.005 + 1e-9:
            bad.append(key)
    detail = ", ".join(parts)
    if bad:
        raise SlicecliError(f"{', '.join(bad)} differ from the card: {detail}")
    return detail


CHECKS = {"slice": check_slice, "single": check_single, "retrieval": check_retrieval}


def check(name: str) -> Check:
    """Run shipped model ``name``'s REFERENCE check in a temporary folder; a mismatch or a run
    that fails (a missing dependency, a corrupt file) is a failed :class:`Check` naming why."""
    model = get_model(name)
    t = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix=f"slicecli-ref-{name}-") as tmp:
        try:
            detail, ok = CHECKS[model.kind](model, Path(tmp)), True
        except SlicecliError as exc:
            detail, ok = str(exc), False
        except ImportError as exc:  # torch missing: the learned extra is not installed
            detail, ok = f"needs {exc.name or exc} (pip install 'slicecli[learned]')", False
        except Exception as exc:  # noqa: BLE001  a bug or a broken install: reported, the other checks still run
            detail, ok = f"internal error {type(exc).__name__}: {first_line(exc)}", False
    return Check(name, ok, detail, time.perf_counter() - t)


def check_all(names=None) -> list:
    return [check(n) for n in (names or MODELS)]
